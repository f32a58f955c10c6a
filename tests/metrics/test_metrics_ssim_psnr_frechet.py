"""SSIM/PSNR against scikit-image and the closed form; Fréchet distance against scipy's sqrtm form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from metrics_helpers import add_noise, natural_images
from skimage.metrics import structural_similarity

from gevrm_cli.metrics.frechet import FeatureStats, frechet_distance
from gevrm_cli.metrics.ssim_psnr import PSNR_CAP_DB, psnr, psnr_uint8, ssim, ssim_uint8


def _skimage_ssim(a: np.ndarray, b: np.ndarray) -> float:
    # metrics.md §4.2/4.3: the Wang / CLOVER settings.
    return structural_similarity(
        a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1
    )


@pytest.mark.parametrize("kind", ["random", "natural"])
@pytest.mark.parametrize("hw", [(32, 32), (40, 27), (11, 11)])
def test_ssim_equals_skimage(kind, hw, rng):
    h, w = hw
    if kind == "random":
        a = rng.random((3, h, w, 3))
        b = np.clip(a + 0.2 * rng.standard_normal(a.shape), 0, 1)
    else:
        a = natural_images(rng, 3, h, w).astype(np.float64) / 255
        b = add_noise((a * 255).astype(np.uint8), 0.05, rng).astype(np.float64) / 255
    ours = ssim(torch.from_numpy(a).permute(0, 3, 1, 2), torch.from_numpy(b).permute(0, 3, 1, 2)).numpy()
    ref = np.array([_skimage_ssim(a[i], b[i]) for i in range(3)])
    np.testing.assert_allclose(ours, ref, atol=1e-6, rtol=0)


def test_ssim_uint8_matches_skimage_on_unit_range(rng):
    a = natural_images(rng, 2, 24, 24)
    b = add_noise(a, 0.1, rng)
    ours = ssim_uint8(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    ref = [_skimage_ssim(a[i] / 255.0, b[i] / 255.0) for i in range(2)]
    np.testing.assert_allclose(ours, ref, atol=1e-6)


def test_ssim_reference_values():
    z = torch.zeros(1, 3, 16, 16, dtype=torch.float64)
    c1 = 0.01**2
    assert ssim(z, z + 1).item() == pytest.approx(c1 / (1 + c1), rel=1e-9)  # 9.999e-05 (metrics.md §4.5)
    x = torch.rand(2, 3, 16, 16, dtype=torch.float64)
    torch.testing.assert_close(ssim(x, x), torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(torch.zeros(1, 3, 10, 30), torch.zeros(1, 3, 10, 30))


def test_psnr_closed_form_per_image(rng):
    a = natural_images(rng, 4, 16, 16)
    b = np.stack([add_noise(a[i], s, rng) for i, s in enumerate([0.01, 0.05, 0.1, 0.3])])
    ours = psnr_uint8(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    mse = ((a / 255.0 - b / 255.0) ** 2).reshape(4, -1).mean(1)
    np.testing.assert_allclose(ours, 10 * np.log10(1 / mse), rtol=1e-12)
    floats = psnr(torch.from_numpy(a / 255.0), torch.from_numpy(b / 255.0)).numpy()
    np.testing.assert_allclose(floats, ours, rtol=1e-12)  # the float and the uint8 entry points agree
    # Per-image values, not the batch-pooled MSE (which would be much lower, metrics.md §4.5).
    assert ours.mean() > 10 * math.log10(1 / mse.mean()) + 1


def test_psnr_reference_values_and_cap():
    z = torch.zeros(2, 3, 8, 8, dtype=torch.float64)
    assert psnr(z, z + 1).tolist() == [0.0, 0.0]
    assert psnr(z, z).tolist() == [PSNR_CAP_DB, PSNR_CAP_DB]  # identical frames: the stated cap, not inf
    same = torch.zeros(1, 8, 8, 3, dtype=torch.uint8)
    assert psnr_uint8(same, same).tolist() == [PSNR_CAP_DB]


def _scipy_fd(mu1, s1, mu2, s2):
    # pytorch-fid's formula with scipy.linalg.sqrtm (no disp argument, metrics.md §1.3).
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    return float((mu1 - mu2) @ (mu1 - mu2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean.real))


@pytest.mark.parametrize(("d", "n"), [(16, 200), (64, 500), (64, 40)])  # the last one is rank-deficient
def test_frechet_matches_scipy(d, n, rng):
    x = rng.standard_normal((n, d)) @ rng.standard_normal((d, d))
    y = rng.standard_normal((n, d)) @ rng.standard_normal((d, d)) * 0.7 + 0.3
    mu1, mu2 = x.mean(0), y.mean(0)
    s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    ref = _scipy_fd(mu1, s1, mu2, s2)
    ours = frechet_distance(*(torch.from_numpy(v) for v in (mu1, s1, mu2, s2)))
    assert ours == pytest.approx(ref, rel=1e-6)


def test_frechet_closed_forms(rng):
    d = 32
    mu1, mu2 = torch.zeros(d, dtype=torch.float64), torch.ones(d, dtype=torch.float64)
    eye = torch.eye(d, dtype=torch.float64)
    assert frechet_distance(mu1, eye, mu2, eye) == pytest.approx(d)  # pytorch-fid's own test, at d = 32
    s1, s2 = torch.from_numpy(rng.random(d)), torch.from_numpy(rng.random(d))
    expected = float(((s1.sqrt() - s2.sqrt()) ** 2).sum()) + d
    assert frechet_distance(mu1, torch.diag(s1), mu2, torch.diag(s2)) == pytest.approx(expected, rel=1e-10)
    a = torch.from_numpy(rng.standard_normal((d, d)))
    s = a @ a.T
    assert frechet_distance(mu1, s, mu1, s) == pytest.approx(0.0, abs=1e-8)


def test_feature_stats_stream_and_merge(rng):
    x = rng.standard_normal((300, 8)) * 3 + 1000.0  # large offset: the shifted sums must not cancel
    st = FeatureStats(8)
    for i in range(0, 300, 37):
        st.update(torch.from_numpy(x[i : i + 37]))
    np.testing.assert_allclose(st.mean().numpy(), x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(st.cov(unbiased=True).numpy(), np.cov(x, rowvar=False), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(
        st.cov(unbiased=False).numpy(), np.cov(x, rowvar=False, bias=True), rtol=1e-9, atol=1e-9
    )
    a, b = FeatureStats(8), FeatureStats(8)
    a.update(torch.from_numpy(x[:100]))
    b.update(torch.from_numpy(x[100:] - 5.0))
    m = a.merge(b)
    both = np.concatenate([x[:100], x[100:] - 5.0])
    assert m.n == 300
    np.testing.assert_allclose(m.cov(unbiased=True).numpy(), np.cov(both, rowvar=False), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="at least 2"):
        FeatureStats(3).cov(unbiased=True)
