"""Helpers for the metrics tests (a uniquely named module: tests/ has no packages)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


def natural_images(rng: np.random.Generator, n: int, h: int, w: int) -> np.ndarray:
    """Smooth colour gradients with a few filled rectangles and discs: uint8 (n, h, w, 3)."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.empty((n, h, w, 3))
    for i in range(n):
        a = rng.uniform(-1, 1, size=(3, 3))
        img = np.stack([a[c, 0] * xx + a[c, 1] * yy + a[c, 2] for c in range(3)], -1)
        for _ in range(3):
            y0, x0 = rng.integers(0, h), rng.integers(0, w)
            r = rng.integers(2, max(3, h // 4))
            col = rng.uniform(0, 1, 3)
            if rng.random() < 0.5:
                img[max(0, y0 - r) : y0 + r, max(0, x0 - r) : x0 + r] = col
            else:
                img[(yy * max(h, w) - y0) ** 2 + (xx * max(h, w) - x0) ** 2 < r * r] = col
        out[i] = img
    out = (out - out.min()) / (out.max() - out.min() + 1e-9)
    return (out * 255).round().astype(np.uint8)


def add_noise(x: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of std ``sigma`` (in [0, 1] units), re-quantised to uint8."""
    y = x.astype(np.float64) / 255 + sigma * rng.standard_normal(x.shape)
    return (np.clip(y, 0, 1) * 255).round().astype(np.uint8)


def write_generated(
    path: Path, generated: np.ndarray, reference: np.ndarray, condition_frames: int = 1, **extra: object
) -> Path:
    """A generated-goals HDF5 per the brief's contract."""
    n = generated.shape[0]
    with h5py.File(path, "w") as f:
        f.attrs.update(
            {
                "format": "gevrm-generated",
                "format_version": 1,
                "fps": 15,
                "condition_frames": condition_frames,
                "planner": "test",
                "steps": 10,
                "cfg_scale": 1.0,
                "created_by": "tests",
                "source": "none",
            }
        )
        f.attrs.update(extra)
        f["generated"] = generated
        f["reference"] = reference
        f["instruction"] = np.array([f"do thing {i}" for i in range(n)], dtype=h5py.string_dtype())
        f["task"] = np.array(["open_drawer"] * n, dtype=h5py.string_dtype())
        f["episode"] = np.arange(n, dtype=np.int64)
        f["start"] = np.arange(n, dtype=np.int64) * 10
    return path
