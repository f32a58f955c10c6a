"""`gevrm generate` writes a generated-goals file that satisfies the cross-area contract."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data import schema as S
from gevrm_cli.policies.gevrm.factory import load_planner, planner_clips


def test_generate_writes_contract_file(tiny_h5: Path, tiny_planner, tmp_path: Path) -> None:
    ckpt_dir, _ = tiny_planner
    out = tmp_path / "gen.h5"
    argv = ["generate", "--planner", str(ckpt_dir), "--data", str(tiny_h5), "--out", str(out)]
    argv += [
        "--condition-frames",
        "5",
        "--steps",
        "3",
        "--cfg",
        "2",
        "--episodes",
        "0-1",
        "--device",
        "cpu",
        "--json",
    ]
    assert run(argv) == 0
    with h5py.File(out, "r") as f:
        assert (
            f.attrs["format"] == S.GENERATED_FORMAT and int(f.attrs["format_version"]) == S.GENERATED_VERSION
        )
        assert (
            int(f.attrs["condition_frames"]) == 5
            and int(f.attrs["steps"]) == 3
            and float(f.attrs["cfg_scale"]) == 2.0
        )
        assert (
            float(f.attrs["fps"]) == 30.0
            and "sha256:" in f.attrs["planner"]
            and f.attrs["source"].endswith("tiny.h5")
        )
        assert "created_by" in f.attrs
        gen, ref = f[S.GEN_GENERATED], f[S.GEN_REFERENCE]
        assert gen.shape == ref.shape == (2, 9, 32, 32, 3) and gen.dtype == ref.dtype == np.uint8
        assert [s.decode() for s in f[S.GEN_INSTRUCTION][...]] == ["open the drawer", "turn on the light"]
        assert [s.decode() for s in f[S.GEN_TASK][...]] == ["open_drawer", "turn_on_lightbulb"]
        assert f[S.GEN_EPISODE][...].tolist() == [0, 1] and f[S.GEN_START][...].tolist() == [0, 30]
        assert f[S.GEN_EPISODE].dtype == np.int64
        # the condition frames decode close to the given context; the rest is a real sample
        ctx_err = np.abs(gen[:, :5].astype(float) - ref[:, :5].astype(float)).mean()
        assert ctx_err < 60, ctx_err
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["samples"] == 2 and summary["frames"] == 9
    cond = summary["conditioning"]  # 5 of 9 pixel frames = 2 of 3 latents, trained at the recipe's >= 25 %
    assert (cond["condition_latents"], cond["goal_latents"], cond["frames_unit"]) == (2, 3, "pixel frames")
    assert cond["train_mask_rate"] >= 0.25
    assert run(argv) == 2  # refuses to overwrite
    assert run([*argv, "--overwrite", "--frames", "8"]) == 2  # illegal frame count: one-line error
    # 9 condition frames = 3 latents: never a training mask of this planner (condition_latents [2])
    assert run([*argv, "--overwrite", "--frames", "17", "--condition-frames", "9"]) == 2


def test_load_planner_api(tiny_planner) -> None:
    ckpt_dir, _ = tiny_planner
    planner = load_planner(ckpt_dir)
    assert planner_clips(ckpt_dir) == (32, 1)  # the recipe's clips.size and frame_interval
    obs = np.zeros((1, 1, 32, 32, 3), np.uint8)
    clip = planner.generate(obs, ["open the drawer"], num_frames=9, steps=2, cfg_scale=1.0)
    assert tuple(clip.shape) == (1, 9, 32, 32, 3)
    with pytest.raises(Exception, match="not a planner"):
        load_planner(ckpt_dir.parent / "missing") if False else load_planner(_vae_dir(ckpt_dir))


def _vae_dir(planner_dir: Path) -> Path:
    return Path(json.loads((planner_dir / "checkpoints/last/config.json").read_text())["vae"])


def test_reconstruct_writes_the_vae_round_trip(tiny_h5: Path, tiny_planner, tmp_path: Path) -> None:
    """--reconstruct: encode → decode of the reference through the planner's VAE (no sampling), so
    its error is the VAE's alone, and deterministic."""
    ckpt_dir, _ = tiny_planner
    base = [
        "generate",
        "--planner",
        str(ckpt_dir),
        "--data",
        str(tiny_h5),
        "--episodes",
        "0-1",
        "--device",
        "cpu",
    ]
    base += ["--condition-frames", "5", "--steps", "2", "--json"]
    assert run([*base, "--out", str(tmp_path / "plan.h5")]) == 0
    assert run([*base, "--reconstruct", "--out", str(tmp_path / "a.h5")]) == 0
    assert run([*base, "--reconstruct", "--out", str(tmp_path / "b.h5"), "--seed", "7"]) == 0
    with (
        h5py.File(tmp_path / "a.h5") as a,
        h5py.File(tmp_path / "b.h5") as b,
        h5py.File(tmp_path / "plan.h5") as p,
    ):
        assert a.attrs["content"] == "vae-reconstruction" and p.attrs["content"] == "planner"
        np.testing.assert_array_equal(a[S.GEN_GENERATED][...], b[S.GEN_GENERATED][...])  # no noise drawn
        ref = a[S.GEN_REFERENCE][...]
        np.testing.assert_array_equal(ref, p[S.GEN_REFERENCE][...])
        want = load_planner(ckpt_dir).reconstruct(ref).numpy()
        np.testing.assert_array_equal(a[S.GEN_GENERATED][...], want)
        assert not np.array_equal(a[S.GEN_GENERATED][:, 5:], p[S.GEN_GENERATED][:, 5:])
    assert run([*base, "--copy-last", "--out", str(tmp_path / "c.h5")]) == 0  # the no-motion bar
    with h5py.File(tmp_path / "c.h5") as c:
        gen, ref = c[S.GEN_GENERATED][...], c[S.GEN_REFERENCE][...]
        assert c.attrs["content"] == "copy-last"
        np.testing.assert_array_equal(gen[:, :5], ref[:, :5])
        assert (gen[:, 5:] == ref[:, 4:5]).all()
    assert run([*base, "--copy-last", "--reconstruct", "--out", str(tmp_path / "x.h5")]) == 2


def test_training_clips_are_the_planners_own_selection(tiny_h5: Path, tiny_planner, tmp_path: Path) -> None:
    """--training-clips samples the clips the planner trained on (stride 2 here), where the default
    takes the first clip of each language window: an overfit check must score what was memorised."""
    from gevrm_cli.config import from_dict
    from gevrm_cli.train.clips import ClipsConfig, VideoClips

    ckpt_dir, _ = tiny_planner
    stored = json.loads((ckpt_dir / "checkpoints/last/config.json").read_text())
    trained = VideoClips(tiny_h5, from_dict(ClipsConfig, stored["clips"], prefix="clips."))
    base = ["generate", str(ckpt_dir), "--data", str(tiny_h5), "--device", "cpu", "--copy-last", "--json"]

    def starts(name: str, *extra: str) -> tuple[list[int], list[int], str]:
        out = tmp_path / f"{name}.h5"
        assert run([*base, "--out", str(out), *extra]) == 0
        with h5py.File(out) as f:
            return f[S.GEN_START][...].tolist(), f[S.GEN_EPISODE][...].tolist(), f.attrs["clips"]

    every, _, kind = starts("all", "--training-clips")
    assert every == trained.starts.tolist() and len(every) > 4 and kind == "training clips"
    windows, _, kind = starts("windows")
    assert windows != every and set(windows) < set(every) and kind == "first clip of each language window"
    some, _, _ = starts("some", "--training-clips", "--max-samples", "3")
    pick = np.linspace(0, len(every) - 1, 3).round().astype(int)
    assert some == [every[i] for i in pick]
    ep0, eps, _ = starts("ep0", "--training-clips", "--episodes", "0")
    assert set(eps) == {0} and ep0 == [s for s, e in zip(every, trained.episodes.tolist()) if e == 0]
    assert run([*base, "--out", str(tmp_path / "f.h5"), "--training-clips", "--frames", "17"]) == 2
