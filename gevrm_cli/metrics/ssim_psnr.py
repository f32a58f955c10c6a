"""SSIM and PSNR per frame, batched in float64 torch. No weights needed.

SSIM follows Wang et al. 2004 with the settings CLOVER / common_metrics use, which equal
``skimage.metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=-1)`` (docs/metrics.md §4.2–4.3):
an 11-tap Gaussian window (σ 1.5, scipy's truncate 3.5 → radius 5), population covariances,
K1 = 0.01, K2 = 0.03, the map averaged over the "valid" region only (skimage filters with reflect
padding and then crops 5 pixels, which leaves exactly the valid convolution), computed per RGB
channel and averaged over channels — no conversion to grey.

PSNR is per frame, 10·log10(1 / MSE) on [0, 1] data, capped at ``PSNR_CAP_DB`` = 100 dB so
identical frames give a finite number (CLOVER returns 100 for MSE < 1e-10; torchmetrics gives
+inf). Per-frame values are averaged afterwards — never the batch-pooled MSE (docs/metrics.md §4.4).
"""

from __future__ import annotations

import torch

SSIM_SIGMA = 1.5
SSIM_RADIUS = int(3.5 * SSIM_SIGMA + 0.5)  # 5 → 11 taps (scipy gaussian_filter, truncate=3.5)
SSIM_K1, SSIM_K2 = 0.01, 0.03
PSNR_CAP_DB = 100.0


def _gaussian_taps(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> torch.Tensor:
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _band(n: int, taps: torch.Tensor) -> torch.Tensor:
    """(n − k + 1, n) matrix whose rows are the taps shifted: M @ v is the "valid" correlation of v."""
    k = taps.numel()
    m = torch.zeros(n - k + 1, n, dtype=taps.dtype, device=taps.device)
    for i in range(k):
        m.diagonal(i).fill_(float(taps[i]))
    return m


def to_unit_nchw(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) → float64 (B, 3, H, W) in [0, 1]."""
    if frames.dtype != torch.uint8:
        raise ValueError(f"expected uint8 frames, got {frames.dtype}")
    return frames.permute(0, 3, 1, 2).to(torch.float64) / 255.0


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM per image for float (B, C, H, W) batches in [0, 1] (data_range 1); returns (B,) float64.

    H and W must be at least 11 (the window size), like skimage.
    """
    if a.shape != b.shape or a.dim() != 4:
        raise ValueError(
            f"ssim: expected two (B, C, H, W) tensors of one shape, got {tuple(a.shape)}, {tuple(b.shape)}"
        )
    bsz, c, h, w = a.shape
    k = 2 * SSIM_RADIUS + 1
    if h < k or w < k:
        raise ValueError(f"ssim: images must be at least {k}×{k} pixels, got {h}×{w}")
    x = a.to(torch.float64).reshape(bsz * c, h, w)
    y = b.to(torch.float64).reshape(bsz * c, h, w)
    taps = _gaussian_taps().to(x.device)
    stack = torch.stack([x, y, x * x, y * y, x * y])  # (5, B·C, H, W)
    # Separable valid filtering as two banded matrix products: float64 GEMMs are much faster than
    # torch's generic one-channel float64 convolution on CPU, and exact to round-off.
    f = _band(h, taps) @ (stack @ _band(w, taps).T)  # (5, B·C, H−10, W−10)
    mx, my, mxx, myy, mxy = f.unbind(0)
    vx, vy, vxy = mxx - mx * mx, myy - my * my, mxy - mx * my
    c1, c2 = SSIM_K1**2, SSIM_K2**2
    s = ((2 * mx * my + c1) * (2 * vxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.reshape(bsz, c, -1).mean(dim=2).mean(dim=1)


def _psnr_from_mse(mse: torch.Tensor, cap_db: float) -> torch.Tensor:
    """min(10·log10(1 / MSE), cap) per image: the one PSNR formula of both entry points."""
    return (10.0 * torch.log10(1.0 / mse.clamp(min=10.0 ** (-cap_db / 10.0)))).clamp(max=cap_db)


def psnr(a: torch.Tensor, b: torch.Tensor, cap_db: float = PSNR_CAP_DB) -> torch.Tensor:
    """PSNR per image for float (B, ...) batches in [0, 1]; returns (B,) float64, capped at ``cap_db``."""
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    d = a.to(torch.float64) - b.to(torch.float64)
    with torch.no_grad():
        return _psnr_from_mse(d.reshape(d.shape[0], -1).pow(2).mean(dim=1), cap_db)


def ssim_uint8(gen: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """SSIM per frame for uint8 (B, H, W, 3) batches; returns (B,)."""
    return ssim(to_unit_nchw(gen), to_unit_nchw(ref))


def psnr_uint8(gen: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """PSNR per frame for uint8 (B, H, W, 3) batches; returns (B,)."""
    if gen.dtype != torch.uint8 or ref.dtype != torch.uint8:
        raise ValueError(f"expected uint8 frames, got {gen.dtype} and {ref.dtype}")
    # Exact integer differences first, then one float64 scale: MSE on [0, 1] = MSE on [0, 255] / 255².
    d = gen.to(torch.int16) - ref.to(torch.int16)
    mse = d.reshape(d.shape[0], -1).to(torch.float64).pow_(2).mean(dim=1) / (255.0 * 255.0)
    return _psnr_from_mse(mse, PSNR_CAP_DB)
