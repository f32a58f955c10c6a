"""Per-key statistics computed at ingest (mean/std/min/max, q01/q99), stored in the file's attrs."""

from __future__ import annotations

from typing import Any

import numpy as np


def array_stats(x: np.ndarray, quantiles: bool = True) -> dict[str, Any]:
    """Statistics over axis 0 of a (N, D) or (N,) array, as lists (JSON-ready)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    x = x.reshape(len(x), -1)
    if len(x) == 0:
        return {"count": 0}
    out: dict[str, Any] = {
        "count": len(x),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
    }
    if quantiles:
        q = quantiles_linear(x, (0.01, 0.99))
        out["q01"], out["q99"] = q[0].tolist(), q[1].tolist()
    return out


def sample_rows(n: int, k: int) -> np.ndarray:
    """Up to ``k`` evenly spaced distinct rows of ``n`` (first and last included): the bounded,
    deterministic sample that image statistics read."""
    idx = np.linspace(0, n - 1, min(n, k)).astype(np.intp)
    return idx[np.r_[True, idx[1:] != idx[:-1]]] if len(idx) else idx  # sorted: no np.unique (numpy.ma)


def quantiles_linear(x: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """``np.quantile(x, qs, axis=0)`` (its default "linear" method) of an (N, D) float array,
    NaN for columns holding a NaN, as numpy gives.

    Why not np.quantile: it calls np.unique, whose first call imports numpy.ma, a large share of an
    ingest's finalize, paid while the workers sit idle (bench/README.md §2.6).
    """
    n = len(x)
    pos = np.asarray(qs, np.float64) * (n - 1)
    lo = np.floor(pos).astype(np.intp)
    hi = np.minimum(lo + 1, n - 1)
    part = np.partition(x, sorted({*lo.tolist(), *hi.tolist()}), axis=0) if n > 1 else x
    a, b = part[lo], part[hi]
    t = (pos - lo)[:, None]
    # numpy's _lerp: from the nearer end, so t = 0 and t = 1 give the order statistics exactly
    out = np.where(t >= 0.5, b - (b - a) * (1 - t), a + (b - a) * t)
    out[:, np.isnan(x).any(0)] = np.nan
    return out


def all_zero(frames: np.ndarray) -> bool:
    """Whether a (T, ...) array is zero everywhere; real frames answer from the first or last
    row without a scan of the whole array."""
    if frames.size == 0:
        return True
    if frames.strides[0] == 0:  # one frame repeated (transfer.Zeros): scanning it once suffices
        return not frames[0].any()
    return not (frames[0].any() or frames[-1].any() or frames.any())


def image_stats(frames: np.ndarray, pixel_step: int = 2) -> dict[str, Any]:
    """Per-channel mean/std of uint8 frames (T, H, W, C) scaled to [0, 1]."""
    # Every ``pixel_step``-th pixel of the sampled frames: the statistics are for normalisation.
    # From a 256-bin histogram per channel: exact, and ~10x cheaper than float mean/var passes.
    c = frames.shape[-1]
    x = np.ascontiguousarray(frames[:, ::pixel_step, ::pixel_step]).reshape(-1, c)
    levels = np.arange(256, dtype=np.float64) / 255.0
    mean, std = [], []
    for k in range(c):
        h = np.bincount(x[:, k], minlength=256).astype(np.float64)
        n = max(h.sum(), 1.0)
        m = float(h @ levels / n)
        mean.append(m)
        std.append(float(np.sqrt(max(h @ (levels - m) ** 2 / n, 0.0))))
    return {"count": int(frames.shape[0]), "mean": mean, "std": std}
