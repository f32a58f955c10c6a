"""The one training loop behind `gevrm train vae|planner|policy`.

A stage hands over a model, ``loss_fn(model, batch) -> (loss, info)``, a Dataset (or DataLoader) and a
:class:`TrainConfig`; the loop does the rest: AdamW with linear warm-up (+ optional cosine decay),
gradient clipping, bf16 autocast, EMA, torchrun DDP (gloo on CPU, nccl on GPU) or FSDP, JSONL/CSV
metrics, atomic safetensors checkpoints and bit-for-bit ``resume`` on CPU.

    cfg = TrainConfig(steps=2000, batch_size=8, lr=1e-4, ema_decay=0.99, out="runs/planner")
    result = train(model, loss_fn, dataset, cfg, config=stage_cfg, progress=bar)

The defaults follow Open-Sora v1.2's trainer as used by the GEVRM planner (opensora.md §7; GEVRM
paper, planner hyperparameter table): AdamW, weight decay 0, betas (0.9, 0.999), a warm-up of
``lr·(step+1)/(warmup+1)`` and then a constant rate, grad-norm clip 1.0, an fp32 EMA updated every step.
Numbers (TrainConfig's defaults): lr 1e-4, eps 1e-15, warm-up 1000, EMA 0.99, batch 6 per process.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.checkpoint import strip_prefixes
from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.batches import Batches, batch_len, to_device
from gevrm_cli.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    is_fsdp,
    rank_seed,
    setup_distributed,
    unwrap_model,
    wrap_model,
)
from gevrm_cli.train.ema import EMA
from gevrm_cli.train.rng import gather_rng, seed_all, set_rng_state
from gevrm_cli.utils import run_metadata, write_json

log = logging.getLogger(__name__)

LossFn = Callable[[nn.Module, Any], tuple[torch.Tensor, dict[str, float]]]


@dataclasses.dataclass
class TrainConfig:
    """The `train:` section shared by every stage recipe."""

    steps: int = 1000
    """Optimizer steps to run (in total, counting the steps of a resumed run)."""
    batch_size: int = 6
    """Samples per step per process (the global batch is batch_size · world_size · grad_accum; GEVRM planner: 6)."""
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
    """Multi-process wrapping: DDP, or FSDP (ZeRO-2 style, CUDA only) for XL models."""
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
        if self.resume and self.overwrite:
            raise ConfigError("train.resume", True, "cannot be combined with overwrite")
        if self.stop_after is not None and self.stop_after < 1:
            raise ConfigError("train.stop_after", self.stop_after, "must be >= 1 or null")
        if self.keep_last < 1:
            raise ConfigError("train.keep_last", self.keep_last, "must be >= 1")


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


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Multiplier of cfg.lr at a step: linear warm-up, then constant or cosine to min_lr."""

    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / (cfg.warmup_steps + 1)  # Open-Sora LinearWarmupLR
        if cfg.schedule == "constant":
            return 1.0
        span = max(cfg.steps - cfg.warmup_steps, 1)
        progress = min((step - cfg.warmup_steps) / span, 1.0)
        floor = cfg.min_lr / cfg.lr
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return f


# --- metrics ----------------------------------------------------------------------------------


class _MetricsLog:
    """metrics.jsonl (every key) + metrics.csv (the first row's columns), rank 0 only."""

    def __init__(self, out: Path, enabled: bool, resume_step: int | None) -> None:
        self.jsonl, self.csv = out / "metrics.jsonl", out / "metrics.csv"
        self.enabled = enabled
        self.columns: list[str] | None = None
        if not enabled:
            return
        rows: list[dict[str, Any]] = []
        if resume_step is not None and self.jsonl.is_file():
            # Rows past the checkpoint came from the interrupted tail and will be logged again.
            for line in self.jsonl.read_text().splitlines():
                if line.strip():
                    row = json.loads(line)
                    if row.get("step", 0) <= resume_step:
                        rows.append(row)
        with self.jsonl.open("w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        self.csv.unlink(missing_ok=True)
        for r in rows:
            self._csv_row(r)

    def _csv_row(self, row: dict[str, Any]) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row)
        with self.csv.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def write(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with self.jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
        self._csv_row(row)


# --- the loop ---------------------------------------------------------------------------------


def _config_dict(config: Any) -> dict[str, Any]:
    if config is None:
        return {}
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return to_dict(config)
    return dict(config)


def _write_yaml(path: Path, data: dict[str, Any]) -> None:
    import yaml

    from gevrm_cli.utils import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(json.loads(json.dumps(data, default=str)), sort_keys=False))


def _model_state(model: nn.Module) -> dict[str, torch.Tensor]:
    if is_fsdp(model):
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        sd = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return strip_prefixes(sd)
    return unwrap_model(model).state_dict()


def _optim_state(model: nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    if is_fsdp(model):
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        return get_optimizer_state_dict(
            model, opt, options=StateDictOptions(full_state_dict=True, cpu_offload=True)
        )
    return opt.state_dict()


def _prepare_out(out: Path, cfg: TrainConfig, info: DistInfo) -> Path | None:
    """Refuse to mix runs; return the checkpoint to resume from (or None)."""
    root = out / "checkpoints"
    has = bool(ckpt.list_checkpoints(root))
    if cfg.resume:
        if not (root / ckpt.LAST).exists():
            raise ConfigError(
                "--resume", str(out), "no checkpoints/last to resume from (start without --resume)"
            )
        return root / ckpt.LAST
    if has:
        if not cfg.overwrite:
            raise ConfigError(
                "--out",
                str(out),
                "already holds checkpoints; pass --resume to continue or --overwrite to start over",
            )
        if info.is_main:
            shutil.rmtree(root, ignore_errors=True)
            for f in ("metrics.jsonl", "metrics.csv"):
                (out / f).unlink(missing_ok=True)
    barrier(info)
    return None


def train(
    model: nn.Module,
    loss_fn: LossFn,
    data: Dataset | DataLoader,
    cfg: TrainConfig,
    *,
    config: Any = None,
    collate_fn: Callable[[list[Any]], Any] | None = None,
    progress: Progress | None = None,
    info: DistInfo | None = None,
) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` optimizer steps; checkpoints and metrics go to ``cfg.out``.

    ``config`` (the stage config: a dataclass or dict with architecture and normalizer stats) is written
    to ``config.yaml`` and to every checkpoint's ``config.json``, so a checkpoint rebuilds its model.
    ``loss_fn`` runs under autocast and receives the batch already on the training device.
    """
    info = info or setup_distributed(cfg.device)
    out = Path(cfg.out)
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
    resume_from = _prepare_out(out, cfg, info)
    cfg_dict = _config_dict(config)
    if info.is_main:
        if config is not None:
            _write_yaml(out / "config.yaml", {**cfg_dict, "train": to_dict(cfg)})
        write_json(out / "run.json", {**run_metadata(), "world_size": info.world_size, "train": to_dict(cfg)})

    seed_all(rank_seed(cfg.seed, info))
    base = unwrap_model(model).to(info.device)
    batches = Batches(data, cfg, info, collate_fn)
    start_step = 0
    state: dict[str, Any] | None = None
    if resume_from is not None:
        weights, _ = ckpt.load_weights(resume_from, ema=False)
        base.load_state_dict(weights)
        state = ckpt.load_train_state(resume_from)
        start_step = int(state["step"])
        batches.epoch, batches.offset = int(state["data_epoch"]), int(state["data_offset"])
        log.info("resuming from %s at step %d", resume_from.resolve(), start_step)

    ema = EMA(base, cfg.ema_decay) if cfg.ema_decay is not None else None
    if ema is not None and resume_from is not None:
        ema_file = ckpt.resolve_checkpoint(resume_from) / ckpt.EMA_FILE
        if ema_file.is_file():
            from safetensors.torch import load_file

            ema.load(load_file(str(ema_file)), info.device)
            ema.num_updates = int(state["ema_updates"]) if state else 0

    wrapped = wrap_model(base, info, cfg.sharding)
    params = [p for p in wrapped.parameters() if p.requires_grad]
    if not params:
        raise ConfigError("model", type(base).__name__, "has no trainable parameters")
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    if state is not None:
        if is_fsdp(wrapped):
            from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

            set_optimizer_state_dict(
                wrapped, opt, state["optimizer"], options=StateDictOptions(full_state_dict=True)
            )
        else:
            opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        rngs = state["rng"]
        if len(rngs) == info.world_size:
            set_rng_state(rngs[info.rank])
        else:  # a different world size cannot continue the same random streams
            seed_all(rank_seed(cfg.seed + start_step, info))

    metrics = _MetricsLog(out, info.is_main, start_step if resume_from is not None else None)
    bar = ensure(progress)
    bar.start(cfg.steps, "train")
    if start_step:
        bar.advance(start_step)
    autocast = torch.autocast(
        device_type=info.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"
    )
    history: list[dict[str, float]] = []
    window: dict[str, list[float]] = {}
    since_ckpt: list[float] = []
    first_loss = final_loss = None
    last_saved: Path | None = None
    t0 = time.perf_counter()
    t_log = t0
    samples = samples_log = 0
    step = start_step
    data_iter = iter(batches)
    wrapped.train()

    end = min(cfg.steps, cfg.stop_after or cfg.steps)
    while step < end:
        opt.zero_grad(set_to_none=True)
        step_loss = 0.0
        infos: dict[str, float] = {}
        for micro in range(cfg.grad_accum):
            batch = to_device(next(data_iter), info.device)
            n = batch_len(batch, cfg.batch_size)
            sync = micro == cfg.grad_accum - 1 or not hasattr(wrapped, "no_sync")
            ctx = wrapped.no_sync() if not sync else _nullctx()
            with ctx:
                with autocast:
                    loss, step_info = loss_fn(wrapped, batch)
                if not torch.isfinite(loss.detach()):
                    raise GevrmError(
                        f"training loss is {loss.item()} at step {step + 1}; lower train.lr "
                        "(or set train.grad_clip) and check the data"
                    )
                (loss / cfg.grad_accum).backward()
            step_loss += float(loss.detach()) / cfg.grad_accum
            for k, v in (step_info or {}).items():
                infos[k] = infos.get(k, 0.0) + float(v) / cfg.grad_accum
            samples += n * info.world_size
        grad_norm = None
        if cfg.grad_clip is not None:
            if is_fsdp(wrapped):
                grad_norm = float(wrapped.clip_grad_norm_(cfg.grad_clip))  # type: ignore[operator]
            else:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
        lr_now = opt.param_groups[0]["lr"]
        opt.step()
        sched.step()
        if ema is not None:
            ema.update(wrapped)
        step += 1

        first_loss = step_loss if first_loss is None else first_loss
        final_loss = step_loss
        since_ckpt.append(step_loss)
        window.setdefault("loss", []).append(step_loss)
        for k, v in infos.items():
            window.setdefault(k, []).append(v)
        now = time.perf_counter()
        bar.advance(1, loss=step_loss, samples_s=round(samples / max(now - t0, 1e-9), 1))

        if step % cfg.log_every == 0 or step == end or step == start_step + 1:
            row: dict[str, float] = {"step": step}
            for k, vals in window.items():
                row[k] = all_reduce_mean(sum(vals) / len(vals), info)
            row["lr"] = lr_now
            if grad_norm is not None:
                row["grad_norm"] = grad_norm
            row["samples_per_s"] = (samples - samples_log) / max(now - t_log, 1e-9)
            row["elapsed_s"] = now - t0
            history.append(row)
            metrics.write(row)
            window, t_log, samples_log = {}, now, samples

        if step % cfg.ckpt_every == 0 or step == end:
            metric = all_reduce_mean(sum(since_ckpt) / len(since_ckpt), info)
            since_ckpt = []
            model_sd = _model_state(wrapped)
            train_state = {
                "step": step,
                "optimizer": _optim_state(wrapped, opt),
                "scheduler": sched.state_dict(),
                "rng": gather_rng(info),
                "data_epoch": batches.epoch,
                "data_offset": batches.offset,
                "ema_updates": ema.num_updates if ema else 0,
            }
            if info.is_main:
                last_saved = ckpt.save_checkpoint(
                    out / "checkpoints",
                    step,
                    model_sd,
                    {**cfg_dict, "train": to_dict(cfg)},
                    train_state,
                    ema_state=ema.state_dict(model_sd) if ema else None,
                    metric=metric,
                    keep_last=cfg.keep_last,
                    keep_top_k=cfg.keep_top_k,
                )
            barrier(info)

    elapsed = time.perf_counter() - t0
    if last_saved is None and (out / "checkpoints" / ckpt.LAST).exists():
        last_saved = out / "checkpoints" / ckpt.LAST
    return TrainResult(
        out=str(out),
        checkpoint=str(last_saved) if last_saved else None,
        steps=step,
        start_step=start_step,
        first_loss=first_loss,
        final_loss=final_loss,
        samples_per_s=samples / max(elapsed, 1e-9),
        elapsed_s=elapsed,
        world_size=info.world_size,
        history=history,
    )


class _nullctx:  # noqa: N801
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None
