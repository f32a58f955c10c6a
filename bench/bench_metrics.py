"""Metric throughput on CPU: gevrm's batched/streaming implementations versus the straightforward
computation, measured in the same run and printed as ratios.

    python bench/bench_metrics.py [--images 64] [--size 128] [--videos 4] [--threads 1]
    python bench/bench_metrics.py --fd-only --fd-samples 32,1000   # just the Fréchet distance

Baselines: per-image scikit-image SSIM and numpy PSNR; per-sample network forwards (batch 1) for
FID / LPIPS / FVD features; all features kept in memory + np.cov + scipy.linalg.sqrtm for the
Fréchet distance. Networks have random weights (same compute as the published ones). Values of
the two sides are checked to agree before a ratio is printed.
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import scipy.linalg
import torch
from skimage.metrics import structural_similarity

from gevrm_cli.metrics.fid import random_fid_inception
from gevrm_cli.metrics.frechet import FeatureStats, frechet_from_stats
from gevrm_cli.metrics.fvd import OwnI3DDetector, random_i3d
from gevrm_cli.metrics.lpips import random_lpips, uint8_to_lpips_input
from gevrm_cli.metrics.ssim_psnr import psnr_uint8, ssim_uint8


def timed(fn, repeat: int = 1):
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def row(name: str, n: int, unit: str, ours: float, base: float) -> None:
    print(
        f"{name:<34} {n / ours:>10.1f} {unit}/s   baseline {n / base:>9.1f} {unit}/s   ratio {base / ours:>6.1f}x"
    )


def natural(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] / size
    base = np.stack([np.sin(6 * xx + 2 * yy), np.cos(5 * yy), xx * yy], -1)
    imgs = base[None] + 0.3 * rng.random((n, 1, 1, 3)) + 0.05 * rng.standard_normal((n, size, size, 3))
    return (np.clip(imgs, 0, 1) * 255).astype(np.uint8)


def ours_fd(x: np.ndarray, y: np.ndarray) -> float:
    """Streaming: float64 running sums over batches of 100 features, eigh-based distance."""
    sa, sb = FeatureStats(x.shape[1]), FeatureStats(x.shape[1])
    for i in range(0, x.shape[0], 100):
        sa.update(torch.from_numpy(x[i : i + 100]))
        sb.update(torch.from_numpy(y[i : i + 100]))
    return frechet_from_stats(sa, sb, unbiased=True)


def scipy_fd(x: np.ndarray, y: np.ndarray) -> float:
    """pytorch-fid's way: all features in memory, np.cov, scipy.linalg.sqrtm."""
    mu1, mu2 = x.mean(0), y.mean(0)
    s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    return float((mu1 - mu2) @ (mu1 - mu2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean.real))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=64)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--videos", type=int, default=4, help="16-frame clips for the full-width I3D")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the box is shared)")
    ap.add_argument("--fd-samples", default="1000", help="comma-separated sample counts N per side")
    ap.add_argument("--fd-only", action="store_true", help="skip the per-image/network rows")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fd_samples = [int(v) for v in args.fd_samples.split(",")]
    rng = np.random.default_rng(0)
    a = natural(rng, args.images, args.size)
    b = np.clip(a.astype(int) + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    n = args.images
    print(
        f"torch {torch.__version__}, {args.threads} torch threads (numpy/scipy: their BLAS default), "
        f"{n} images of {args.size}², {args.videos} clips 16×224²\n"
    )
    if not args.fd_only:
        networks_and_pixels(args, rng, a, b, ta, tb)
    fd_rows(rng, fd_samples)


def networks_and_pixels(args, rng, a, b, ta, tb) -> None:
    n = args.images

    t_ours, ours = timed(lambda: ssim_uint8(ta, tb).numpy(), 3)
    t_base, base = timed(
        lambda: np.array(
            [
                structural_similarity(
                    a[i] / 255.0,
                    b[i] / 255.0,
                    gaussian_weights=True,
                    sigma=1.5,
                    use_sample_covariance=False,
                    data_range=1,
                    channel_axis=-1,
                )
                for i in range(n)
            ]
        )
    )
    assert np.allclose(ours, base, atol=1e-6)
    row("SSIM (vs per-image skimage)", n, "img", t_ours, t_base)

    t_ours, ours = timed(lambda: psnr_uint8(ta, tb).numpy(), 3)

    def psnr_loop() -> np.ndarray:
        out = []
        for i in range(n):
            mse = np.mean((a[i] / 255.0 - b[i] / 255.0) ** 2)
            out.append(10 * np.log10(1 / mse))
        return np.array(out)

    t_base, base = timed(psnr_loop, 3)
    assert np.allclose(ours, base)
    row("PSNR (vs per-image numpy)", n, "img", t_ours, t_base)

    with torch.inference_mode():
        lp = random_lpips(0)
        xa, xb = uint8_to_lpips_input(ta), uint8_to_lpips_input(tb)
        t_ours, ours = timed(lambda: torch.cat([lp(xa[i : i + 32], xb[i : i + 32]) for i in range(0, n, 32)]))
        t_base, base = timed(lambda: torch.cat([lp(xa[i : i + 1], xb[i : i + 1]) for i in range(n)]))
        assert torch.allclose(ours, base, rtol=1e-4, atol=1e-6)
        row("LPIPS alex (batch 32 vs 1)", n, "img", t_ours, t_base)

        inc = random_fid_inception(0)
        m = min(n, 16)
        xf = ta[:m].permute(0, 3, 1, 2).float() / 255
        t_ours, ours = timed(lambda: inc(xf))
        t_base, base = timed(lambda: torch.cat([inc(xf[i : i + 1]) for i in range(m)]))
        assert torch.allclose(ours, base, rtol=1e-3, atol=1e-4)
        row("FID InceptionV3 2048-d (batch vs 1)", m, "img", t_ours, t_base)

        det = OwnI3DDetector(random_i3d(0, width=1.0))
        v = torch.from_numpy(natural(rng, args.videos * 16, 64)).reshape(args.videos, 16, 64, 64, 3)
        t_ours, ours = timed(lambda: det(v))
        t_base, base = timed(lambda: torch.cat([det(v[i : i + 1]) for i in range(args.videos)]))
        assert torch.allclose(ours, base, rtol=1e-3, atol=1e-3)
        row("FVD I3D 400-d, full width (batch vs 1)", args.videos, "video", t_ours, t_base)


def fd_rows(rng: np.random.Generator, fd_samples: list[int]) -> None:
    for ns in fd_samples:
        for d, label in ((2048, "FID-like"), (400, "FVD-like")):
            fd_row(rng, ns, d, label)


def fd_row(rng: np.random.Generator, ns: int, d: int, label: str) -> None:
    x = rng.standard_normal((ns, d)) @ rng.standard_normal((d, d)) / np.sqrt(d)
    y = rng.standard_normal((ns, d)) @ rng.standard_normal((d, d)) / np.sqrt(d) + 0.1
    t_ours, fo = timed(functools.partial(ours_fd, x, y))
    t_base, fb = timed(functools.partial(scipy_fd, x, y))
    # N <= d: rank-deficient covariances, where sqrtm's round-off grows; a looser check.
    tol = 1e-6 if ns > d else 1e-3
    assert abs(fo - fb) <= tol * abs(fb), (fo, fb)
    print(
        f"{'Fréchet ' + label + f' d={d}, N={ns}':<34} ours {t_ours:>6.2f} s   scipy sqrtm {t_base:>6.2f} s   "
        f"ratio {t_base / t_ours:>6.1f}x   (rel. diff {abs(fo - fb) / fb:.1e})"
    )


if __name__ == "__main__":
    main()
