"""Log generated goal videos beside their ground truth, with the instruction and per-frame PSNR/SSIM.

    gen = read_generated("runs/generate/goals.h5")           # the generated-goals contract (BRIEF)
    with open_recording("gevrm-viz-goals", opts, blueprint=goals_blueprint(...)) as rec:
        log_goals(rec, gen, samples=range(8))

Per sample ``i``: ``sample_i/generated`` and ``sample_i/reference`` (JPEG frames on the ``frame``
timeline; the first ``condition_frames`` are the given context), ``sample_i/instruction`` and, when
``gevrm_cli.metrics.ssim_psnr`` is importable, ``sample_i/metrics/psnr|ssim`` on the predicted frames.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.viz.png import encode_jpeg, goal_strip, stack_rows

log = logging.getLogger(__name__)


@dataclass
class GeneratedGoals:
    """An open generated-goals file: arrays are read per sample, on demand."""

    path: Path
    f: Any
    n: int
    fps: float
    condition_frames: int
    instruction: list[str]
    task: list[str]
    episode: np.ndarray
    start: np.ndarray

    def frames(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(generated, reference) uint8 (T, H, W, 3) of sample ``i``."""
        return self.f[S.GEN_GENERATED][i], self.f[S.GEN_REFERENCE][i]

    def close(self) -> None:
        self.f.close()


def _strs(ds: Any) -> list[str]:
    return [s.decode() if isinstance(s, bytes) else str(s) for s in ds[...]]


def read_generated(path: str | Path) -> GeneratedGoals:
    """Open and check a generated-goals HDF5 (format ``gevrm-generated``, written by `gevrm generate`)."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(path, "file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetFormatError(path, f"not a readable HDF5 file: {str(e).splitlines()[0]}") from None
    try:
        fmt = f.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt != S.GENERATED_FORMAT:
            raise DatasetFormatError(
                path, f"format is {fmt!r}, expected {S.GENERATED_FORMAT!r} (from `gevrm generate`)"
            )
        for k in (S.GEN_GENERATED, S.GEN_REFERENCE):
            if k not in f:
                raise DatasetFormatError(path, f"missing dataset {k!r}")
        g, r = f[S.GEN_GENERATED], f[S.GEN_REFERENCE]
        if g.ndim != 5 or g.shape[-1] != 3 or g.dtype != np.uint8:
            raise DatasetFormatError(
                path, f"'generated' must be uint8 (N, T, H, W, 3), got {g.dtype} {g.shape}"
            )
        if r.shape != g.shape:
            raise DatasetFormatError(path, f"'reference' shape {r.shape} differs from 'generated' {g.shape}")
        n = int(g.shape[0])

        def col(name: str, default: Any) -> Any:
            return f.get(name, default)

        instr = _strs(col(S.GEN_INSTRUCTION, np.asarray([""] * n)))
        task = _strs(col(S.GEN_TASK, np.asarray([""] * n)))
        return GeneratedGoals(
            path=path,
            f=f,
            n=n,
            fps=float(f.attrs.get("fps", 0.0)) or 1.0,
            condition_frames=int(f.attrs.get("condition_frames", 0)),
            instruction=instr,
            task=task,
            episode=np.asarray(col(S.GEN_EPISODE, np.full(n, -1))[...], np.int64),
            start=np.asarray(col(S.GEN_START, np.full(n, -1))[...], np.int64),
        )
    except Exception:
        f.close()
        raise


def select_samples(n: int, samples: list[int] | None, max_samples: int) -> list[int]:
    """Sample indices to show: the given ones (checked), else the first ``max_samples``."""
    if samples:
        bad = [i for i in samples if not 0 <= i < n]
        if bad:
            raise ConfigError("--sample", bad, f"out of range: the file has samples 0..{n - 1}")
        return list(samples)
    return list(range(min(n, max_samples)))


def frame_metrics(gen: np.ndarray, ref: np.ndarray) -> dict[str, np.ndarray] | None:
    """Per-frame PSNR and SSIM from ``gevrm_cli.metrics.ssim_psnr``; None when it is not available."""
    try:
        m = importlib.import_module("gevrm_cli.metrics.ssim_psnr")
        import torch
    except ImportError:
        log.info("gevrm_cli.metrics.ssim_psnr not importable; skipping per-frame PSNR/SSIM")
        return None
    g, r = torch.from_numpy(np.ascontiguousarray(gen)), torch.from_numpy(np.ascontiguousarray(ref))
    out = {"psnr": m.psnr_uint8(g, r).numpy()}
    if min(gen.shape[1:3]) >= 11:  # SSIM's 11×11 window
        out["ssim"] = m.ssim_uint8(g, r).numpy()
    return out


def log_goals(
    rec: Any,
    gen: GeneratedGoals,
    samples: list[int],
    metrics: bool = True,
    jpeg_quality: int = 90,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Log each sample's generated and reference video on one ``frame`` timeline; return counts and means."""
    import rerun as rr

    bar = ensure(progress)
    bar.start(len(samples), "log samples")
    c = gen.condition_frames
    sums: dict[str, list[float]] = {}
    for i in samples:
        g, r = gen.frames(i)
        t = len(g)
        name = f"sample_{i}"
        frame = np.arange(t)
        idx = [rr.TimeColumn("frame", sequence=frame), rr.TimeColumn("time", duration=frame / gen.fps)]
        for kind, video in (("generated", g), ("reference", r)):
            rec.log(f"{name}/{kind}", rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
            rec.send_columns(
                f"{name}/{kind}",
                indexes=idx,
                columns=rr.EncodedImage.columns(blob=[encode_jpeg(x, jpeg_quality) for x in video]),
            )
        text = (
            f"**{gen.instruction[i]}**\n\ntask: {gen.task[i] or '?'} · episode {int(gen.episode[i])} · "
            f"source row {int(gen.start[i])} · frames 0–{c - 1} are the given context, {c}–{t - 1} are generated"
        )
        rec.log(f"{name}/instruction", rr.TextDocument(text, media_type="text/markdown"), static=True)
        if metrics and t > c:
            vals = frame_metrics(g[c:], r[c:])
            for k, v in (vals or {}).items():
                rec.log(f"{name}/metrics/{k}", rr.SeriesLines(names=[k.upper()]), static=True)
                rec.send_columns(
                    f"{name}/metrics/{k}",
                    indexes=[rr.TimeColumn("frame", sequence=frame[c:])],
                    columns=rr.Scalars.columns(scalars=np.asarray(v, np.float64)),
                )
                sums.setdefault(k, []).append(float(np.mean(v)))
        bar.advance(1)
    summary: dict[str, Any] = {
        "samples": len(samples),
        "frames_per_sample": int(gen.f[S.GEN_GENERATED].shape[1]),
    }
    summary.update({f"mean_{k}": float(np.mean(v)) for k, v in sums.items()})
    return summary


def goals_png(gen: GeneratedGoals, samples: list[int], path: str | Path, max_frames: int = 16) -> Path:
    """A static comparison: per sample, generated frames above ground truth (PNG)."""
    from gevrm_cli.viz.png import write_png

    rows = []
    for i in samples:
        g, r = gen.frames(i)
        step = max(1, int(np.ceil(len(g) / max_frames)))
        rows.append(goal_strip(g[::step], r[::step]))
    return write_png(path, stack_rows(rows))


__all__ = ["GeneratedGoals", "frame_metrics", "goals_png", "log_goals", "read_generated", "select_samples"]
