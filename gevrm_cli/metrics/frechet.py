"""Streaming feature statistics and the Fréchet distance between two Gaussians, in float64 torch.

FID and FVD both compare N(μ_g, Σ_g) with N(μ_r, Σ_r) fitted to network features:

    FD = ||μ_g − μ_r||² + tr(Σ_g) + tr(Σ_r) − 2 tr √(Σ_g Σ_r)

Features are never all kept in memory: ``FeatureStats`` accumulates n, Σx and Σxxᵀ in float64
(as StyleGAN-V's ``FeatureStats`` and torchmetrics' FID do), so a run over thousands of videos
holds one D×D matrix per side.
"""

from __future__ import annotations

import torch


class FeatureStats:
    """Running float64 sums of x and x xᵀ over feature vectors (one row per sample).

    The sums are taken around a fixed shift (the first batch's mean) so that Σxxᵀ − nμμᵀ does not
    cancel catastrophically when features have a large mean relative to their spread; the shift
    changes nothing mathematically.
    """

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.n = 0
        self.shift: torch.Tensor | None = None
        self.sum = torch.zeros(dim, dtype=torch.float64)
        self.sum_outer = torch.zeros(dim, dim, dtype=torch.float64)

    def update(self, features: torch.Tensor) -> None:
        """Add a batch of features, shape (B, dim)."""
        x = features.detach().to(device="cpu", dtype=torch.float64).reshape(-1, self.dim)  # (B, D)
        if x.shape[0] == 0:
            return
        if self.shift is None:
            self.shift = x.mean(0)
        x = x - self.shift
        self.sum += x.sum(0)
        self.sum_outer += x.T @ x
        self.n += x.shape[0]

    def merge(self, other: FeatureStats) -> FeatureStats:
        """A new FeatureStats holding the samples of both (used to combine splits into the total)."""
        out = FeatureStats(self.dim)
        for part in (self, other):
            if part.n == 0:
                continue
            if out.shift is None:
                out.shift = part.shift.clone()
            # Re-centre the other part's sums on out.shift: Σ(x−a) = Σ(x−b) + n(b−a).
            d = part.shift - out.shift  # (D,)
            s = part.sum + part.n * d
            out.sum_outer += (
                part.sum_outer
                + torch.outer(part.sum, d)
                + torch.outer(d, part.sum)
                + part.n * torch.outer(d, d)
            )
            out.sum += s
            out.n += part.n
        return out

    def mean(self) -> torch.Tensor:
        if self.n == 0:
            raise ValueError("FeatureStats: no samples")
        return self.shift + self.sum / self.n

    def cov(self, unbiased: bool) -> torch.Tensor:
        """Covariance: unbiased (N−1, pytorch-fid's np.cov) or biased (1/N, StyleGAN-V's FVD)."""
        if self.n < 2:
            raise ValueError(f"FeatureStats: covariance needs at least 2 samples, have {self.n}")
        m = self.sum / self.n  # mean of the shifted samples
        c = self.sum_outer - self.n * torch.outer(m, m)
        return c / (self.n - 1 if unbiased else self.n)


def _sqrtm_psd(a: torch.Tensor) -> torch.Tensor:
    """Symmetric PSD square root via eigh, eigenvalues clamped at 0."""
    evals, evecs = torch.linalg.eigh(a)
    return (evecs * evals.clamp(min=0).sqrt()) @ evecs.T


def trace_sqrt_product(sigma1: torch.Tensor, sigma2: torch.Tensor) -> torch.Tensor:
    """tr √(Σ1 Σ2), computed as Σᵢ √λᵢ(Σ1^½ Σ2 Σ1^½).

    Σ1Σ2 is similar to the PSD matrix Σ1^½ Σ2 Σ1^½, so both have the same (real, ≥ 0) eigenvalues;
    the symmetric form uses eigh, which is fast and never fails to converge on rank-deficient
    covariances (docs/metrics.md §1.8, method (b); TF-GAN's trace_sqrt_product idea).
    """
    s1 = 0.5 * (sigma1 + sigma1.T)
    s2 = 0.5 * (sigma2 + sigma2.T)
    r = _sqrtm_psd(s1)
    m = r @ s2 @ r
    m = 0.5 * (m + m.T)
    return torch.linalg.eigvalsh(m).clamp(min=0).sqrt().sum()


def frechet_distance(
    mu1: torch.Tensor, sigma1: torch.Tensor, mu2: torch.Tensor, sigma2: torch.Tensor
) -> float:
    """Fréchet distance between two Gaussians, float64, clamped at 0 (tiny negatives are round-off)."""
    mu1, mu2 = mu1.to(torch.float64), mu2.to(torch.float64)
    sigma1, sigma2 = sigma1.to(torch.float64), sigma2.to(torch.float64)
    if mu1.shape != mu2.shape or sigma1.shape != sigma2.shape:
        raise ValueError(f"frechet_distance: shapes differ: {tuple(mu1.shape)} vs {tuple(mu2.shape)}")
    diff = mu1 - mu2
    fd = diff @ diff + torch.trace(sigma1) + torch.trace(sigma2) - 2.0 * trace_sqrt_product(sigma1, sigma2)
    return max(float(fd), 0.0)


def frechet_from_stats(a: FeatureStats, b: FeatureStats, unbiased: bool) -> float:
    """Fréchet distance between the Gaussians fitted to two FeatureStats."""
    return frechet_distance(a.mean(), a.cov(unbiased), b.mean(), b.cov(unbiased))
