"""FID / FVD / LPIPS behave like distances: 0 on identical sets, growing with added noise.

These use *random-init* networks with fixed seeds (no pretrained weights can be downloaded here),
so they check the plumbing — preprocessing, feature statistics, the distance — not the published
numbers. For speed FID uses the real InceptionV3 layout cut at its 64-d block (pytorch-fid's
dims=64) and FVD a reduced-width I3D of ours (width 1/16; the full one takes seconds per clip on CPU).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from metrics_helpers import add_noise, natural_images, write_generated

from gevrm_cli.errors import GevrmError
from gevrm_cli.metrics.fid import random_fid_inception
from gevrm_cli.metrics.frechet import FeatureStats, frechet_from_stats
from gevrm_cli.metrics.fvd import OwnI3DDetector, random_i3d, select_clip
from gevrm_cli.metrics.lpips import random_lpips, uint8_to_lpips_input
from gevrm_cli.metrics.run import MetricsConfig, Networks, compute_metrics

NOISE = (0.02, 0.1, 0.3)


def _fd(feats_a: torch.Tensor, feats_b: torch.Tensor, unbiased: bool) -> float:
    a, b = FeatureStats(feats_a.shape[1]), FeatureStats(feats_b.shape[1])
    a.update(feats_a)
    b.update(feats_b)
    return frechet_from_stats(a, b, unbiased)


def test_fid_zero_on_identical_and_grows_with_noise(rng):
    net = random_fid_inception(seed=0, dims=64)
    x = natural_images(rng, 12, 32, 32)

    def feats(imgs: np.ndarray) -> torch.Tensor:
        with torch.no_grad():
            return net(torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255)

    fx = feats(x)
    assert _fd(fx, fx, unbiased=True) == pytest.approx(0.0, abs=1e-6)
    scores = [_fd(fx, feats(add_noise(x, s, rng)), unbiased=True) for s in NOISE]
    assert scores[0] < scores[1] < scores[2], scores


def test_lpips_zero_on_identical_and_grows_with_noise(rng):
    net = random_lpips(seed=0)
    x = natural_images(rng, 4, 64, 64)
    with torch.no_grad():
        x_in = uint8_to_lpips_input(torch.from_numpy(x))
        assert net(x_in, x_in).abs().max().item() == 0.0
        d = [
            net(x_in, uint8_to_lpips_input(torch.from_numpy(add_noise(x, s, rng)))).mean().item()
            for s in NOISE
        ]
    assert 0 < d[0] < d[1] < d[2], d


def test_fvd_zero_on_identical_and_grows_with_noise(rng):
    det = OwnI3DDetector(random_i3d(seed=0, width=0.0625))
    v = natural_images(rng, 4 * 16, 24, 24).reshape(4, 16, 24, 24, 3)
    fv = det(torch.from_numpy(v))
    assert fv.shape == (4, 400)
    assert _fd(fv, fv, unbiased=False) == pytest.approx(0.0, abs=1e-6)
    scores = [_fd(fv, det(torch.from_numpy(add_noise(v, s, rng))), unbiased=False) for s in NOISE]
    assert scores[0] < scores[1] < scores[2], scores


def test_select_clip_policies():
    v = torch.arange(5, dtype=torch.uint8).view(1, 5, 1, 1, 1).expand(2, 5, 2, 2, 3)
    assert select_clip(torch.zeros(2, 20, 2, 2, 3, dtype=torch.uint8)).shape == (2, 16, 2, 2, 3)
    padded = select_clip(v, 16, "pad")
    assert padded.shape == (2, 16, 2, 2, 3)
    assert padded[0, :, 0, 0, 0].tolist() == [0, 1, 2, 3, 4] + [4] * 11
    with pytest.raises(ValueError, match="--short-clips pad"):
        select_clip(v, 16, "error")


def _tiny_networks() -> Networks:
    return Networks(
        fid=random_fid_inception(0, dims=64),
        lpips=random_lpips(0),
        fvd=OwnI3DDetector(random_i3d(0, width=0.0625)),
        notes={m: "random-init test network" for m in ("fid", "fvd", "lpips", "fvd_pair")},
    )


def test_pipeline_identical_videos_give_perfect_scores(tmp_path, rng):
    ref = natural_images(rng, 4 * 18, 32, 32).reshape(4, 18, 32, 32, 3)
    path = write_generated(tmp_path / "same.h5", ref.copy(), ref, condition_frames=2)
    cfg = MetricsConfig(
        generated=path, metrics=("fvd", "fvd_pair", "ssim", "psnr"), force=True, per_timestep=True
    )
    res = compute_metrics(cfg, networks=_tiny_networks())
    s = res.summaries
    assert res.counts["evaluated_frames"] == 16 and res.counts["condition_frames"] == 2
    assert s["ssim"].mean == pytest.approx(1.0) and s["psnr"].mean == 100.0
    assert s["fvd"].mean == pytest.approx(0.0, abs=1e-6) and s["fvd_pair"].mean == 0.0
    assert len(s["ssim"].per_timestep["mean"]) == 16
    assert any("fvd: N = 4 clips" in w for w in res.warnings)  # small-N warning, with N
    d = res.to_dict()
    assert d["per_video"][0]["instruction"] == "do thing 0" and len(d["per_video"][0]["ssim_per_frame"]) == 16


def test_pipeline_identical_images_fid_lpips_with_splits(tmp_path, rng):
    ref = natural_images(rng, 6 * 3, 32, 32).reshape(6, 3, 32, 32, 3)
    path = write_generated(tmp_path / "same.h5", ref.copy(), ref, condition_frames=1)
    cfg = MetricsConfig(
        generated=path, metrics=("fid", "lpips"), fid_dims=64, force=True, per_timestep=True, splits=2
    )
    s = compute_metrics(cfg, networks=_tiny_networks()).summaries
    assert s["lpips"].mean == 0.0 and s["fid"].mean == pytest.approx(0.0, abs=1e-6)
    assert s["fid"].n == 6 * 2 and len(s["fid"].splits) == 2 and s["fid"].std is not None
    assert len(s["fid"].per_timestep["value"]) == 2


def test_pipeline_streaming_matches_one_batch(tiny_generated):
    net = _tiny_networks()
    base = dict(generated=tiny_generated, metrics=("fid", "lpips", "ssim", "psnr"), fid_dims=64, force=True)
    one = compute_metrics(MetricsConfig(**base, batch_videos=4, batch_frames=64), networks=net)
    many = compute_metrics(MetricsConfig(**base, batch_videos=1, batch_frames=1), networks=net)
    for m in ("fid", "lpips", "ssim", "psnr"):
        assert one.summaries[m].mean == pytest.approx(many.summaries[m].mean, rel=1e-5)
    assert one.summaries["ssim"].mean < 1.0


def test_pipeline_refusals(tmp_path, tiny_generated, rng):
    net = _tiny_networks()
    with pytest.raises(GevrmError, match=r"fid: only 8 frames per side .*--force"):
        compute_metrics(MetricsConfig(generated=tiny_generated, metrics=("fid",), fid_dims=64), networks=net)
    with pytest.raises(GevrmError, match=r"FVD needs 16-frame clips but the videos have 2 evaluated frames"):
        compute_metrics(MetricsConfig(generated=tiny_generated, metrics=("fvd",), force=True), networks=net)
    res = compute_metrics(
        MetricsConfig(generated=tiny_generated, metrics=("fvd",), force=True, short_clips="pad"), networks=net
    )
    assert any("padded from 2 to 16" in n for n in res.summaries["fvd"].notes)
    with pytest.raises(GevrmError, match="all 3 frames are condition frames"):
        compute_metrics(
            MetricsConfig(generated=tiny_generated, metrics=("ssim",), condition_frames=3), networks=net
        )
