"""Show the five evaluation perturbations (GEVRM paper §5: shift, rotation, color, occlusion, noise) on sample frames.

    frames = sample_frames("calvin_d.h5", camera="rgb_static", count=8)   # or load_image("x.png")[None]
    log_perturbations(rec, frames, seed=0)

``perturb/clean`` holds each sample frame and ``perturb/<kind>`` the same frame perturbed, on the
``sample`` timeline; the perturbation functions come from ``gevrm_cli.perturb`` (the ones `gevrm eval
--perturb` uses), so what you see is what the policy sees.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.errors import ConfigError, DatasetFormatError, GevrmError
from gevrm_cli.viz.png import encode_jpeg, side_by_side, stack_rows, write_png

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def perturbation_api() -> tuple[tuple[str, ...], Callable[..., np.ndarray]]:
    """(PERTURBATIONS, apply_perturbation) from gevrm_cli.perturb, with a clear error if it is absent."""
    try:
        m = importlib.import_module("gevrm_cli.perturb")
    except ImportError as e:
        raise GevrmError(f"gevrm_cli.perturb is not available in this install ({e})") from None
    return tuple(m.PERTURBATIONS), m.apply_perturbation


def load_image(path: str | Path) -> np.ndarray:
    """An image file → RGB uint8 (H, W, 3)."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetFormatError(path, "not a readable image (png/jpg)")
    return np.ascontiguousarray(img[..., ::-1])


def sample_frames(path: str | Path, camera: str | None, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` frames spread over a gevrm dataset (random rows, sorted), uint8 (K, H, W, 3)."""
    from gevrm_cli.data.reader import open_dataset

    with open_dataset(path) as ds:
        cam = camera or ("rgb_static" if "rgb_static" in ds.cameras else (ds.cameras or [None])[0])
        if cam is None:
            raise DatasetFormatError(path, "has no cameras")
        n = ds.n_frames
        if n == 0:
            raise DatasetFormatError(path, "has no frames")
        rows = np.sort(rng.choice(n, size=min(count, n), replace=False))
        return ds.read_frame_rows(cam, rows)


def load_frames(source: str | Path, camera: str | None, count: int, seed: int) -> np.ndarray:
    """Frames from an image file or a gevrm HDF5 dataset."""
    source = Path(source)
    if source.suffix.lower() in IMAGE_SUFFIXES:
        return load_image(source)[None]
    return sample_frames(source, camera, count, np.random.default_rng(seed))


def perturb_all(
    frames: np.ndarray,
    seed: int,
    kinds: Sequence[str] | None = None,
    apply: Callable[..., np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """{kind: perturbed frames (K, H, W, 3)} with one generator per kind, seeded from ``seed``."""
    if apply is None or kinds is None:
        known, fn = perturbation_api()
        kinds = known if kinds is None else kinds
        apply = apply or fn
        bad = [k for k in kinds if k not in known]
        if bad:
            raise ConfigError("--kind", bad, f"unknown perturbation (known: {', '.join(known)})")
    out = {}
    for j, kind in enumerate(kinds):
        rng = np.random.default_rng([seed, j])
        out[kind] = np.stack([np.asarray(apply(f.copy(), kind, rng), np.uint8) for f in frames])
    return out


def log_perturbations(
    rec: Any, frames: np.ndarray, perturbed: dict[str, np.ndarray], jpeg_quality: int = 92
) -> dict[str, Any]:
    """Log clean and perturbed frames on the ``sample`` timeline; return counts."""
    import rerun as rr

    idx = [rr.TimeColumn("sample", sequence=np.arange(len(frames)))]
    for name, imgs in (("clean", frames), *perturbed.items()):
        rec.log(f"perturb/{name}", rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
        rec.send_columns(
            f"perturb/{name}",
            indexes=idx,
            columns=rr.EncodedImage.columns(blob=[encode_jpeg(f, jpeg_quality) for f in imgs]),
        )
    return {"samples": len(frames), "perturbations": len(perturbed)}


def perturb_png(frames: np.ndarray, perturbed: dict[str, np.ndarray], path: str | Path) -> Path:
    """A grid: one row per sample frame, columns clean then each perturbation."""
    rows = [side_by_side([frames[i], *(v[i] for v in perturbed.values())], gap=2) for i in range(len(frames))]
    return write_png(path, stack_rows(rows, gap=2))


__all__ = [
    "load_frames",
    "load_image",
    "log_perturbations",
    "perturb_all",
    "perturb_png",
    "perturbation_api",
    "sample_frames",
]
