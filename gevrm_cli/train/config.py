"""The `train:` recipe section every stage shares (:class:`TrainConfig`) and what a run returns.

Its own module so that the data side (`train.batches`) and the stages can name the config without
importing the loop in `train.trainer`. Defaults follow Open-Sora v1.2's trainer as the GEVRM planner
uses it (docs/opensora.md §7; GEVRM paper, planner hyperparameter table).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from gevrm_cli.errors import ConfigError


@dataclasses.dataclass
class TrainConfig:
    """The `train:` section shared by every stage recipe."""

    steps: int = 1000
    """Optimizer steps to run (in total, counting the steps of a resumed run)."""
    batch_size: int = 6
    """Samples per step per process (the global batch is batch_size · world_size · grad_accum; GEVRM planner: 6)."""
    global_batch_size: int | None = None
    """Samples per optimizer step over all processes; when set, it replaces batch_size with
    global_batch_size / (world_size · grad_accum), an error unless that divides evenly."""
    grad_accum: int = 1
    """Micro-batches accumulated per optimizer step."""
    lr: float = 1e-4
    """Peak learning rate (GEVRM planner: 1e-4)."""
    weight_decay: float = 0.0
    """AdamW weight decay (Open-Sora: 0)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    eps: float = 1e-15
    """AdamW epsilon (GEVRM planner / Open-Sora: 1e-15; Adam's usual 1e-8 for the policy)."""
    warmup_steps: int = 1000
    """Linear warm-up length: lr·(step+1)/(warmup+1) (Open-Sora's LinearWarmupLR; GEVRM planner: 1000)."""
    schedule: Literal["constant", "cosine"] = "constant"
    """After warm-up: keep lr (Open-Sora) or cosine-decay it to min_lr at the last step."""
    min_lr: float = 0.0
    """Final learning rate of the cosine schedule."""
    grad_clip: float | None = 1.0
    """Max global gradient norm (None = no clipping)."""
    divergence_factor: float | None = 1000.0
    """Stop with an error, before saving, once a logged mean loss exceeds both this multiple of the
    lowest one so far and the first (a run that blew up keeps its earlier checkpoints); None turns
    the check off."""
    ema_decay: float | None = 0.99
    """EMA decay per step (GEVRM planner: 0.99); None turns EMA off."""
    stop_after: int | None = None
    """Stop (with a checkpoint) at this step although the schedule spans `steps`; resume later."""
    log_every: int = 10
    """Steps between rows of metrics.jsonl / metrics.csv."""
    ckpt_every: int = 500
    """Steps between checkpoints (the last step is always saved)."""
    keep_last: int = 2
    """Newest checkpoints to keep (besides `last`)."""
    keep_top_k: int = 0
    """Also keep the k checkpoints with the lowest mean training loss since the previous one."""
    seed: int = 0
    """Base seed; each torchrun rank uses seed·world_size + rank."""
    device: str = "auto"
    """auto, cpu, cuda, cuda:N."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """bf16 = autocast to bfloat16 (fp32 master weights), as Open-Sora trains."""
    sharding: Literal["ddp", "fsdp"] = "ddp"
    """Multi-process wrapping: DDP, or FSDP (``fully_shard`` per block, ZeRO-2; CPU needs >= 2 processes) for XL models."""
    num_workers: int = 0
    """DataLoader worker processes."""
    shuffle: bool = True
    """Shuffle the samples each epoch (a fixed permutation per (seed, epoch))."""
    out: str = "runs/train"
    """Output folder: checkpoints/, metrics.jsonl, metrics.csv, config.yaml, run.json."""
    resume: bool = False
    """Continue from out/checkpoints/last."""
    overwrite: bool = False
    """Delete existing checkpoints and metrics in `out` before starting."""

    def __post_init__(self) -> None:
        positive = {"steps": self.steps, "batch_size": self.batch_size, "grad_accum": self.grad_accum}
        positive |= {"log_every": self.log_every, "ckpt_every": self.ckpt_every}
        for name, v in positive.items():
            if v < 1:
                raise ConfigError(f"train.{name}", v, "must be >= 1")
        if not self.lr > 0:
            raise ConfigError("train.lr", self.lr, "must be > 0")
        if self.warmup_steps < 0:
            raise ConfigError("train.warmup_steps", self.warmup_steps, "must be >= 0")
        if self.ema_decay is not None and not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError("train.ema_decay", self.ema_decay, "must be in [0, 1) or null")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ConfigError("train.grad_clip", self.grad_clip, "must be > 0 or null")
        if self.divergence_factor is not None and not self.divergence_factor > 1:
            raise ConfigError("train.divergence_factor", self.divergence_factor, "must be > 1 or null")
        if self.resume and self.overwrite:
            raise ConfigError("train.resume", True, "cannot be combined with overwrite")
        if self.stop_after is not None and self.stop_after < 1:
            raise ConfigError("train.stop_after", self.stop_after, "must be >= 1 or null")
        if self.keep_last < 1:
            raise ConfigError("train.keep_last", self.keep_last, "must be >= 1")
        if self.global_batch_size is not None and self.global_batch_size < 1:
            raise ConfigError("train.global_batch_size", self.global_batch_size, "must be >= 1 or null")

    def per_process(self, world_size: int) -> TrainConfig:
        """This config for ``world_size`` processes: batch_size derived from global_batch_size (if set)."""
        if self.global_batch_size is None:
            return self
        n = world_size * self.grad_accum
        if self.global_batch_size % n:
            raise ConfigError(
                "train.global_batch_size", self.global_batch_size,
                f"is not divisible by {world_size} processes x grad_accum {self.grad_accum}",
            )  # fmt: skip
        return dataclasses.replace(self, batch_size=self.global_batch_size // n)

    def batch_line(self, world_size: int) -> str:
        """The batch arithmetic in one line, as training prints it at the start."""
        c = self.per_process(world_size)
        total = c.batch_size * world_size * c.grad_accum
        return (
            f"batch: {c.batch_size} per process x {world_size} process(es) x grad_accum {c.grad_accum} "
            f"= {total} samples per optimizer step"
        )


@dataclasses.dataclass
class TrainResult:
    """Plain numbers and paths from one run."""

    out: str
    checkpoint: str | None
    steps: int
    start_step: int
    first_loss: float | None
    final_loss: float | None
    samples_per_s: float
    elapsed_s: float
    world_size: int
    history: list[dict[str, float]]

    def summary(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("history")
        return d
