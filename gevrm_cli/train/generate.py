"""`gevrm generate`: sample goal videos with a trained planner into a generated-goals HDF5 file.

For each selected language window, the first ``condition_frames`` frames and the instruction go
to the planner (GEVRM paper §4.1: "predict the future from the current observation(s)"), which
samples a clip of ``frames`` frames; the ground truth of the same rows is stored beside it.
File contract (brief, "Generated-goals file"; names in data/schema.py)::

    attrs: format="gevrm-generated", format_version=1, fps, condition_frames, planner, steps,
           cfg_scale, created_by, source, seed, sampler_deviations (models/flow.py)
    generated, reference (N, T, H, W, 3) uint8     instruction, task (N,) str     episode, start (N,) int64

Python API for closed-loop evaluation: ``planner = load_planner(ckpt, device)``
(``policies.gevrm.factory``), then
``planner.generate(obs, [instruction], num_frames=..., steps=..., cfg_scale=...)``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from gevrm_cli import __version__
from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict
from gevrm_cli.data import schema as S
from gevrm_cli.errors import ConfigError, DatasetFormatError, GevrmError
from gevrm_cli.models.flow import SAMPLER_DEVIATIONS
from gevrm_cli.models.vae3d import check_frame_count
from gevrm_cli.policies.gevrm.algorithm1 import check_planner_condition
from gevrm_cli.policies.gevrm.factory import load_planner
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.clips import ClipsConfig, VideoClips, evenly_spaced, resize_crop
from gevrm_cli.utils import atomic_path, resolve_device, sha256_file

log = logging.getLogger(__name__)


def resize_frames(frames: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """(B, T, H, W, 3) uint8 → (B, T, size, size, 3) uint8 with the training transform (cover + centre crop)."""
    x = torch.as_tensor(frames)
    out = [resize_crop(clip, size) for clip in x]  # each (3, T, s, s) in [-1, 1]
    v = torch.stack(out)  # (B, 3, T, s, s)
    return ((v + 1) * 127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 4, 1).contiguous()


@dataclasses.dataclass
class GenerateConfig:
    """What to generate."""

    planner: str = ""
    """Planner checkpoint (or run folder)."""
    data: str = ""
    """Source dataset (gevrm HDF5 with language windows)."""
    out: str = "gen.h5"
    """Generated-goals HDF5 to write."""
    condition_frames: int = 5
    """Given context PIXEL frames at the start of each clip (GEVRM test table: 5 = 2 latent frames);
    must be a conditioning the planner's training masks cover (policies/gevrm/algorithm1.py)."""
    frames: int | None = None
    """Total PIXEL frames per clip, context included (default: the planner's training length)."""
    steps: int | None = None
    """Euler steps (default: the planner's flow.num_sampling_steps; GEVRM: 50)."""
    cfg_scale: float | None = None
    """Text guidance scale (default: the planner's flow.cfg_scale)."""
    episodes: list[int] | None = None
    """Only these episodes (default: all)."""
    max_samples: int | None = None
    """At most this many clips (evenly spread over the selection)."""
    batch_size: int = 4
    """Clips sampled at once."""
    seed: int = 0
    """Seed of the initial noise (batch i uses seed + i)."""
    device: str = "auto"
    """cpu, cuda, auto."""
    precision: str = "auto"
    """Sampling autocast: auto (bf16 on CUDA, fp32 on CPU), fp32 or bf16 (``utils.inference_dtype``)."""
    ema: bool = True
    """Sample with the EMA weights when the checkpoint has them."""
    overwrite: bool = False
    """Replace an existing output file."""
    reconstruct: bool = False
    """Write the planner's VAE reconstruction of each reference clip instead of a sampled plan (its
    metrics are the ceiling of the planner's: what the VAE alone loses)."""
    copy_last: bool = False
    """Write the last condition frame repeated (a plan that predicts no motion): the bar a planner's
    per-frame SSIM/PSNR must clear to show it predicts anything."""
    training_clips: bool = False
    """Sample the planner's own training clips (the clip selection its checkpoint records: stride,
    max_clips, held ends) from ``data``, the file they came from, instead of one clip per language
    window: an overfit check must regenerate what it trained on, not its neighbours."""

    def __post_init__(self) -> None:
        if self.condition_frames < 1:
            raise ConfigError("--condition-frames", self.condition_frames, "must be >= 1")
        if self.batch_size < 1:
            raise ConfigError("--batch-size", self.batch_size, "must be >= 1")
        if self.reconstruct and self.copy_last:
            raise ConfigError("--copy-last", True, "cannot be combined with --reconstruct")
        if self.steps is not None and self.steps < 1:
            raise ConfigError("--steps", self.steps, "must be >= 1")


@dataclasses.dataclass
class GenerateResult:
    out: str
    samples: int
    frames: int
    condition_frames: int
    conditioning: dict[str, Any]
    """Condition and clip lengths in pixel and latent frames, and the training-mask rate of the pattern."""
    size: int
    steps: int
    cfg_scale: float
    seconds: float
    seconds_per_sample: float
    mse_generated_vs_reference: float
    sampler_deviations: list[str] = dataclasses.field(default_factory=lambda: list(SAMPLER_DEVIATIONS))
    """How the sampler departs from Open-Sora v1.2 (models/flow.py)."""

    def summary(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _content(cfg: GenerateConfig) -> str:
    """What the ``generated`` array holds (the file's ``content`` attribute)."""
    return "copy-last" if cfg.copy_last else "vae-reconstruction" if cfg.reconstruct else "planner"


def generate_goals(cfg: GenerateConfig, progress: Progress | None = None) -> GenerateResult:
    """Sample one goal clip per selected language window; write the generated-goals file atomically."""
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise DatasetFormatError(out, "output exists (use --overwrite to replace it)")
    device = resolve_device(cfg.device)
    planner = load_planner(cfg.planner, device, ema=cfg.ema, precision=cfg.precision)
    stored = ckpt.read_checkpoint_config(cfg.planner)
    tc = from_dict(ClipsConfig, stored.get("clips", {}), prefix="clips.")  # the clips it was trained on
    frames = cfg.frames or tc.frames
    mf = planner.cfg.vae.micro_frame_size
    check_frame_count(frames, "--frames", mf)
    check_frame_count(cfg.condition_frames, "--condition-frames", mf)
    if cfg.condition_frames >= frames:
        raise ConfigError(
            "--condition-frames", cfg.condition_frames, f"must be smaller than --frames ({frames})"
        )
    conditioning = check_planner_condition(planner.cfg, cfg.condition_frames, frames, "--condition-frames")
    steps = cfg.steps or planner.cfg.flow.num_sampling_steps
    cfg_scale = planner.cfg.flow.cfg_scale if cfg.cfg_scale is None else cfg.cfg_scale

    if cfg.training_clips:
        if frames != tc.frames:
            raise ConfigError(
                "--frames", frames, f"--training-clips samples the planner's {tc.frames}-frame clips"
            )
        clips = VideoClips(cfg.data, tc)  # then narrowed: a filter at construction would pick other clips
        pick = np.arange(len(clips))
        if cfg.episodes is not None:
            pick = pick[np.isin(clips.episodes, cfg.episodes)]
        if cfg.max_samples is not None and len(pick) > cfg.max_samples:
            pick = pick[evenly_spaced(len(pick), cfg.max_samples)]
        clips.keep(pick)
    else:  # one clip per language window, starting at the window's first row
        sel = dataclasses.replace(tc, frames=frames, stride=10**12, source="lang", max_clips=cfg.max_samples)
        clips = VideoClips(cfg.data, sel, episodes=cfg.episodes)
    n = len(clips)
    if n == 0:
        raise GevrmError(f"nothing to generate: {clips.selection_report()}")
    ckpt_dir = ckpt.resolve_checkpoint(cfg.planner)
    planner_id = f"{ckpt_dir.resolve()} sha256:{sha256_file(ckpt_dir / ckpt.MODEL_FILE)[:16]}"
    bar = ensure(progress)
    bar.start(n, "generate")
    t0 = time.perf_counter()
    sq_err = 0.0
    size = tc.size
    with atomic_path(out, suffix=".h5") as tmp, h5py.File(tmp, "w") as f:
        shape = (n, frames, size, size, 3)
        chunks = (1, frames, size, size, 3)
        gen = f.create_dataset(S.GEN_GENERATED, shape, dtype=np.uint8, chunks=chunks, compression="gzip")
        ref = f.create_dataset(S.GEN_REFERENCE, shape, dtype=np.uint8, chunks=chunks, compression="gzip")
        strs = h5py.string_dtype("utf-8")
        f.create_dataset(S.GEN_INSTRUCTION, data=np.array(clips.texts, dtype=object), dtype=strs)
        f.create_dataset(S.GEN_TASK, data=np.array(clips.tasks, dtype=object), dtype=strs)
        f.create_dataset(S.GEN_EPISODE, data=clips.episodes.astype(np.int64))
        f.create_dataset(S.GEN_START, data=clips.starts.astype(np.int64))
        f.attrs.update(
            {
                "format": S.GENERATED_FORMAT,
                "format_version": S.GENERATED_VERSION,
                "fps": float(planner.cfg.fps),
                "condition_frames": int(cfg.condition_frames),
                "condition_latents": int(conditioning["condition_latents"]),
                "planner": planner_id,
                "steps": int(steps),
                "cfg_scale": float(cfg_scale),
                "created_by": f"gevrm {__version__} generate",
                "source": str(Path(cfg.data).resolve()),
                "seed": int(cfg.seed),
                # Where the sampler departs from Open-Sora's on purpose (models/flow.py docstring).
                "sampler_deviations": "; ".join(SAMPLER_DEVIATIONS),
                "content": _content(cfg),
                "clips": "training clips" if cfg.training_clips else "first clip of each language window",
            }
        )
        for b0 in range(0, n, cfg.batch_size):
            idx = range(b0, min(b0 + cfg.batch_size, n))
            truth = np.stack(
                [clips.read_video(int(clips.starts[i]), int(clips.holds[i])) for i in idx]
            )  # (B, T, H, W, 3)
            truth = resize_frames(truth, size)
            g = torch.Generator(device).manual_seed(cfg.seed + b0)
            if cfg.copy_last:
                out_frames = (
                    truth[:, cfg.condition_frames - 1 : cfg.condition_frames].expand_as(truth).clone()
                )
                out_frames[:, : cfg.condition_frames] = truth[:, : cfg.condition_frames]
            elif cfg.reconstruct:
                out_frames = planner.reconstruct(truth)
            else:
                out_frames = planner.generate(
                    truth[:, : cfg.condition_frames],
                    [clips.texts[i] for i in idx],
                    num_frames=frames,
                    steps=steps,
                    cfg_scale=cfg_scale,
                    generator=g,
                )  # (B, T, s, s, 3) uint8
            gen[b0 : b0 + len(idx)] = out_frames.numpy()
            ref[b0 : b0 + len(idx)] = truth.numpy()
            diff = out_frames[:, cfg.condition_frames :].float() - truth[:, cfg.condition_frames :].float()
            sq_err += float((diff / 255.0).pow(2).mean()) * len(idx)
            bar.advance(len(idx))
    elapsed = time.perf_counter() - t0
    return GenerateResult(
        out=str(out),
        samples=n,
        frames=frames,
        condition_frames=cfg.condition_frames,
        conditioning=conditioning,
        size=size,
        steps=steps,
        cfg_scale=cfg_scale,
        seconds=elapsed,
        seconds_per_sample=elapsed / n,
        mse_generated_vs_reference=sq_err / n,
    )
