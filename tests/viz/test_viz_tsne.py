"""Exact t-SNE (numpy) and `gevrm viz tsne`: clusters separate, perplexity is calibrated, views per checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from viz_helpers import rrd_entities, two_clusters, write_embeddings

from gevrm_cli.cli.app import run
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.viz.embeddings import knn_accuracy, load_embeddings, time_in_trajectory
from gevrm_cli.viz.tsne import TSNEConfig, _sq_dists, conditional_probabilities, kl_divergence, tsne


def _nearest_centroid_acc(xy: np.ndarray, lab: np.ndarray) -> float:
    cents = np.stack([xy[lab == c].mean(0) for c in (0, 1)])
    pred = np.argmin(((xy[:, None] - cents[None]) ** 2).sum(-1), axis=1)
    return float((pred == lab).mean())


def test_two_gaussian_clusters_separate() -> None:
    x, lab = two_clusters(160, 20, gap=6.0, seed=0)
    xy = tsne(x, TSNEConfig(perplexity=20, n_iter=400, seed=0))
    assert xy.shape == (160, 2) and xy.dtype == np.float32
    assert _nearest_centroid_acc(xy, lab) >= 0.95
    # and it optimised something: the layout is far more faithful than a random one
    rng = np.random.default_rng(1)
    assert kl_divergence(x, xy, 20) < 0.6 * kl_divergence(x, rng.normal(size=xy.shape), 20)


def test_perplexity_binary_search_hits_target() -> None:
    x = np.random.default_rng(0).normal(size=(120, 5))
    for perp in (5.0, 15.0):
        p = conditional_probabilities(_sq_dists(x), perp)
        np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-9)
        assert np.all(np.diag(p) == 0)
        h = -(p * np.log(np.where(p > 0, p, 1.0))).sum(1)
        np.testing.assert_allclose(np.exp(h), perp, rtol=1e-3)


def test_deterministic_and_edge_sizes() -> None:
    x = np.random.default_rng(0).normal(size=(30, 4))
    cfg = TSNEConfig(n_iter=50, seed=3)
    np.testing.assert_array_equal(tsne(x, cfg), tsne(x, cfg))
    assert tsne(x[:1]).shape == (1, 2)
    assert tsne(x[:3]).shape == (3, 2)
    assert tsne(x[:6], TSNEConfig(n_iter=20)).shape == (6, 2)  # perplexity clamped to (N-1)/3
    with pytest.raises(ValueError):
        tsne(np.full((5, 2), np.nan))
    with pytest.raises(ConfigError):
        TSNEConfig(perplexity=0)


def test_knn_and_time_helpers() -> None:
    xy = np.array([[0, 0], [0, 0.1], [5, 5], [5, 5.1]], float)
    assert knn_accuracy(xy, ["a", "a", "b", "b"], k=1) == 1.0
    t = time_in_trajectory(np.array([0, 0, 0, 1]), ["a", "a", "a", "a"], np.array([10, 20, 30, 7]))
    np.testing.assert_allclose(t, [0.0, 0.5, 1.0, 0.0])


def test_cli_two_views_side_by_side(tmp_path: Path) -> None:
    sa = write_embeddings(tmp_path / "sa.npz", gap=8.0)
    nosa = write_embeddings(tmp_path / "nosa.h5", gap=0.0, goal_key="z_goal")  # h5 and the z_goal alias
    rrd = tmp_path / "tsne.rrd"
    args = ["viz", "tsne", str(sa), str(nosa), "--label", "SA", "--label", "no-SA"]
    assert (
        run([*args, "--iters", "300", "--perplexity", "10", "--save", str(rrd), "--png", str(tmp_path)]) == 0
    )
    ents = rrd_entities(rrd)
    assert "AnnotationContext:context" in ents["/tsne"]["cols"]
    for name in ("SA", "no-SA"):
        for view in ("by_task", "by_time"):
            for part in ("current", "goal"):
                e = ents[f"/tsne/{name}/{view}/{part}"]
                assert e["static_rows"] == 1 and "Points2D:labels" in e["cols"]
        assert "Points2D:class_ids" in ents[f"/tsne/{name}/by_task/current"]["cols"]
        assert "Points2D:colors" in ents[f"/tsne/{name}/by_time/current"]["cols"]
    summary = json.loads(rrd.with_suffix(".json").read_text())
    assert summary["SA/current_points"] == 60 and summary["tasks"] == 2
    assert summary["SA/method"] == "exact"  # auto, 120 points (current + goal)
    assert summary["SA/current_knn_task_acc"] >= 0.95 > summary["no-SA/current_knn_task_acc"]
    assert Path(summary["png"]).stat().st_size > 1000


def test_cli_embeddings_positional_or_old_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """EMBEDDINGS... is positional; the older --embeddings (hidden) gives the same views; both is an error."""
    a, b = write_embeddings(tmp_path / "a.npz", gap=8.0), write_embeddings(tmp_path / "b.npz", gap=0.0)
    base = ["viz", "tsne", "--iters", "60", "--perplexity", "10"]
    views = []
    for i, spelling in enumerate(([str(a), str(b)], ["--embeddings", str(a), "--embeddings", str(b)])):
        rrd = tmp_path / f"t{i}.rrd"
        assert run([*base, *spelling, "--save", str(rrd), "--json"]) == 0
        summary = json.loads(rrd.with_suffix(".json").read_text())
        views.append({k: v for k, v in summary.items() if k.startswith(("a/", "b/", "tasks"))})
    assert views[0] == views[1] and "a/method" in views[0] and "b/method" in views[0]
    capsys.readouterr()
    assert run([*base, str(a), "--embeddings", str(b), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--embeddings" in err and "give it once" in err


def test_cli_method_choice(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    emb = write_embeddings(tmp_path / "e.npz", gap=8.0)
    base = ["viz", "tsne", "--embeddings", str(emb), "--iters", "60", "--perplexity", "10"]
    rrd = tmp_path / "t.rrd"
    assert run([*base, "--method", "torch", "--save", str(rrd)]) == 0
    assert json.loads(rrd.with_suffix(".json").read_text())["e/method"] == "torch"
    capsys.readouterr()
    assert run([*base, "--method", "umap", "--save", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert "tsne.method" in err and "must be one of auto, exact, torch, bh, fft" in err


def test_cli_and_loader_errors(tmp_path: Path) -> None:
    assert run(["viz", "tsne", "--save", str(tmp_path / "x.rrd")]) == 2
    assert (
        run(["viz", "tsne", "--policy", str(tmp_path), "--save", str(tmp_path / "x.rrd")]) == 2
    )  # no --data
    bad = tmp_path / "bad.npz"
    np.savez(bad, z=np.zeros((3, 2)))
    with pytest.raises(DatasetFormatError, match="missing arrays"):
        load_embeddings(bad)
    emb = load_embeddings(write_embeddings(tmp_path / "e.npz", gap=1.0, n=10))
    assert len(emb) == 10 and emb.z_goal is not None and emb.goal_frame[0] == 5


@pytest.mark.parametrize("method", ["torch", "bh", "fft"])
def test_fast_methods_keep_the_exact_neighbourhoods(method: str) -> None:
    """torch and openTSNE against the exact numpy reference on the same points: the share of
    10-NN kept in 2-D within 0.05 of the exact layout's, clusters as separable, KL within 15 %."""
    from gevrm_cli.viz.embeddings import neighbourhood_preservation

    rng = np.random.default_rng(0)
    centres = rng.normal(size=(4, 16)) * 4
    lab = rng.integers(0, 4, 300)
    x = centres[lab] + rng.normal(size=(300, 16))
    ref = tsne(x, TSNEConfig(perplexity=30, n_iter=500, seed=0, method="exact"))
    fast = tsne(x, TSNEConfig(perplexity=30, n_iter=500, seed=0, method=method))
    assert fast.shape == (300, 2) and fast.dtype == np.float32
    p_ref, p_fast = neighbourhood_preservation(x, ref), neighbourhood_preservation(x, fast)
    assert p_ref > 0.3 and p_fast >= p_ref - 0.05, (p_ref, p_fast)
    labels = [str(v) for v in lab]
    assert knn_accuracy(fast, labels) >= knn_accuracy(ref, labels) - 0.02 >= 0.9
    assert kl_divergence(x, fast, 30) <= 1.15 * kl_divergence(x, ref, 30)
    # trustworthiness (Venna & Kaski): are 2-D neighbours true neighbours? within 0.01 of exact
    from sklearn.manifold import trustworthiness

    t_ref, t_fast = trustworthiness(x, ref, n_neighbors=10), trustworthiness(x, fast, n_neighbors=10)
    assert t_ref > 0.9 and t_fast >= t_ref - 0.01, (t_ref, t_fast)


def test_method_choice_and_blocked_neighbours() -> None:
    from gevrm_cli.viz.embeddings import nearest_neighbours
    from gevrm_cli.viz.tsne import resolve_method

    assert resolve_method("auto", 100) == "exact" and resolve_method("auto", 1000) == "torch"
    assert resolve_method("auto", 5000) == "bh" and resolve_method("auto", 20_000) == "fft"
    assert resolve_method("exact", 50_000) == "exact"
    with pytest.raises(ConfigError, match="tsne.method"):
        TSNEConfig(method="umap")
    with pytest.raises(ConfigError, match="exact t-SNE is limited"):
        tsne(np.zeros((7000, 2)), TSNEConfig(method="exact"))
    with pytest.raises(ConfigError, match="torch t-SNE is limited"):
        tsne(np.zeros((7000, 2)), TSNEConfig(method="torch"))
    x = np.random.default_rng(1).normal(size=(300, 3))
    d = ((x[:, None] - x[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_array_equal(nearest_neighbours(x, 5, block=64), np.argsort(d, axis=1)[:, :5])


def test_torch_method_takes_the_exact_methods_steps() -> None:
    """The torch rearrangement computes the numpy reference's gradients and updates: the first steps
    agree to float32 rounding (later ones drift apart, as any two float orders of t-SNE do), in the
    exaggerated phase and after it; the caller's torch thread count is left as it was, and a run
    repeats exactly."""
    import torch

    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 8)) + np.repeat(np.eye(8)[:4] * 5, 50, axis=0)
    for ee in (250, 0):  # exaggerated and plain steps
        cfg = dict(perplexity=20, n_iter=2, seed=1, exaggeration_iters=ee)
        ref = tsne(x, TSNEConfig(method="exact", **cfg))
        got = tsne(x, TSNEConfig(method="torch", **cfg))
        assert got.dtype == np.float32 and got.shape == (200, 2)
        scale = np.abs(ref - tsne(x, TSNEConfig(method="exact", **{**cfg, "n_iter": 1}))).max()
        assert scale > 0 and np.abs(got - ref).max() < 1e-3 * scale, (np.abs(got - ref).max(), scale)
    threads = torch.get_num_threads()
    tsne(x, TSNEConfig(method="torch", n_iter=2, n_jobs=1))
    assert torch.get_num_threads() == threads
    again = [tsne(x, TSNEConfig(method="torch", n_iter=60, seed=1)) for _ in range(2)]
    np.testing.assert_array_equal(again[0], again[1])  # reproducible run to run


def test_tsne_png_names_its_colours_and_says_goals_share_a_point() -> None:
    """The PNG carries a legend panel: each task's palette colour beside its name, and the goal note."""
    import numpy as np

    from gevrm_cli.viz.png import legend, palette

    colors = palette(3)
    entries = [(f"task_{i}", tuple(int(v) for v in colors[i])) for i in range(3)]
    panel = legend(entries, height=200, notes=("goal embeddings (z-hat): one point",))
    assert panel.shape == (200, 240, 3)
    for i in range(3):  # the dot of entry i sits at x = 10, y = 10 + 14 i, in that entry's colour
        assert np.abs(panel[10 + 14 * i, 10].astype(int) - colors[i].astype(int)).max() <= 8
    assert (panel[50:60, 4:200] < 200).any()  # the note's text is drawn below the entries
    many = legend([(f"t{i}", (0, 0, 0)) for i in range(40)], height=120)
    assert (many[:, 20:] < 128).any() and many.shape[0] == 120  # overflow is counted, not drawn off-panel
