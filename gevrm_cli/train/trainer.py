"""The one training loop behind `gevrm train vae|planner|policy`.

A stage hands over a model, ``loss_fn(model, batch) -> (loss, info)``, a Dataset (or DataLoader) and a
:class:`TrainConfig`; the loop does the rest: AdamW with linear warm-up (+ optional cosine decay),
gradient clipping, bf16 autocast, EMA, torchrun DDP (gloo on CPU, nccl on GPU) or FSDP, JSONL/CSV
metrics, atomic safetensors checkpoints and bit-for-bit ``resume`` on CPU.

    cfg = TrainConfig(steps=2000, batch_size=8, lr=1e-4, ema_decay=0.99, out="runs/planner")
    result = train(model, loss_fn, dataset, cfg, config=stage_cfg, progress=bar)

The defaults follow Open-Sora v1.2's trainer as used by the GEVRM planner (docs/opensora.md §7; GEVRM
paper, planner hyperparameter table): AdamW, weight decay 0, betas (0.9, 0.999), a warm-up of
``lr·(step+1)/(warmup+1)`` and then a constant rate, grad-norm clip 1.0, an fp32 EMA updated every step.
Numbers (TrainConfig's defaults): lr 1e-4, eps 1e-15, warm-up 1000, EMA 0.99, batch 6 per process.
"""

# size: one loop for every stage: restore (incl. DDP <-> FSDP resume), step, log, checkpoint, fit;
# split, each part would need the others' state (optimizer, EMA, wrapped model, RNG).
from __future__ import annotations

import copy
import csv
import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.checkpoint import strip_prefixes
from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.batches import Batches, batch_len, to_device
from gevrm_cli.train.config import TrainConfig, TrainResult
from gevrm_cli.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    clip_grad_norm,
    is_fsdp,
    no_sync,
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


# --- the run ----------------------------------------------------------------------------------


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


def _load_optim_state(
    model: nn.Module, opt: torch.optim.Optimizer, state: dict[str, Any], names: list[str]
) -> None:
    """Load an optimizer state saved under either mode: DDP/one process saves integer ids, FSDP
    parameter names (the full state dict); a checkpoint of the other mode is converted by name."""
    by_name = any(isinstance(i, str) for g in state["param_groups"] for i in g["params"])
    if is_fsdp(model):
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        if not by_name:
            state = _optim_ids_to_names(state, names)
        set_optimizer_state_dict(model, opt, state, options=StateDictOptions(full_state_dict=True))
        return
    if by_name:
        state = _optim_names_to_ids(state, names)
    opt.load_state_dict(state)


def _optim_ids_to_names(state: dict[str, Any], names: list[str]) -> dict[str, Any]:
    ids = [i for g in state["param_groups"] for i in g["params"]]
    if sorted(ids) != list(range(len(names))):
        n = len(ids)
        raise ConfigError("--resume", "ddp", f"optimizer state of {n} parameters does not fit this fsdp run")
    return {
        "state": {names[i]: v for i, v in state["state"].items()},
        "param_groups": [{**g, "params": [names[i] for i in g["params"]]} for g in state["param_groups"]],
    }


def _optim_names_to_ids(state: dict[str, Any], names: list[str]) -> dict[str, Any]:
    index = {n: i for i, n in enumerate(names)}
    missing = [n for g in state["param_groups"] for n in g["params"] if n not in index]
    if missing or len(index) != sum(len(g["params"]) for g in state["param_groups"]):
        raise ConfigError("--resume", "fsdp", f"optimizer state does not fit this ddp run ({missing[:1]})")
    return {
        "state": {index[n]: v for n, v in state["state"].items()},
        "param_groups": [{**g, "params": [index[n] for n in g["params"]]} for g in state["param_groups"]],
    }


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


@dataclasses.dataclass
class StepStats:
    """What one optimizer step measured: means over its micro-batches, and the lr it used."""

    loss: float
    infos: dict[str, float]
    lr: float
    grad_norm: float | None


class Trainer:
    """One training run, read top to bottom: ``__init__`` builds, ``fit`` loops ``step → log → checkpoint``.

    Construction prepares ``cfg.out`` (refusing to mix runs), seeds this rank, moves the model to the
    device, wraps it (DDP/FSDP) and builds AdamW and the schedule; with ``cfg.resume`` it continues the
    run in ``checkpoints/last`` (``restore``). ``config`` (the stage config: a dataclass or dict with the
    architecture and normalizer stats) is written to ``config.yaml`` and to every checkpoint's
    ``config.json``, so a checkpoint rebuilds its model. ``loss_fn`` runs under autocast and receives the
    batch already on the training device.
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        data: Dataset | DataLoader,
        cfg: TrainConfig,
        *,
        config: Any = None,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        progress: Progress | None = None,
        info: DistInfo | None = None,
        evaluate: Callable[[nn.Module], dict[str, float]] | None = None,
    ) -> None:
        self.cfg, self.loss_fn = cfg, loss_fn
        self.evaluate = evaluate
        self.info = info = info or setup_distributed(cfg.device)
        self.cfg = cfg = cfg.per_process(info.world_size)  # global_batch_size -> batch_size per process
        self.out = Path(cfg.out)
        if info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        resume_from = _prepare_out(self.out, cfg, info)
        self.run_config = {**_config_dict(config), "train": to_dict(cfg)}  # saved with every checkpoint
        if info.is_main:
            if config is not None:
                _write_yaml(self.out / "config.yaml", self.run_config)
            batch = cfg.batch_line(info.world_size)  # what one optimizer step sees, over all processes
            meta = {**run_metadata(), "world_size": info.world_size, "batch": batch, "train": to_dict(cfg)}
            write_json(self.out / "run.json", meta)

        seed_all(rank_seed(cfg.seed, info))
        self.base = unwrap_model(model).to(info.device)
        self.batches = Batches(data, cfg, info, collate_fn)
        if resume_from is not None:
            # Weights go in before wrapping (FSDP shards what it wraps) and before the EMA copies them.
            weights, _ = ckpt.load_weights(resume_from, ema=False)
            self.base.load_state_dict(weights)
        sharded = cfg.sharding == "fsdp"
        self.ema = EMA(self.base, cfg.ema_decay) if cfg.ema_decay is not None and not sharded else None
        self.model = wrap_model(self.base, info, cfg.sharding)
        if cfg.ema_decay is not None and sharded:  # under FSDP the shadow is of this rank's shards only
            self.ema = EMA(self.model, cfg.ema_decay)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        if not self.params:
            raise ConfigError("model", type(self.base).__name__, "has no trainable parameters")
        self.opt = torch.optim.AdamW(
            self.params, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay
        )
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lr_lambda(cfg))
        self.start_step = self.step_num = 0
        if resume_from is not None:
            self.restore(resume_from)
        self.end_step = min(cfg.steps, cfg.stop_after or cfg.steps)

        self.metrics = _MetricsLog(
            self.out, info.is_main, self.start_step if resume_from is not None else None
        )
        self.bar = ensure(progress)
        self.autocast = torch.autocast(
            device_type=info.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"
        )
        self.data = iter(self.batches)  # a generator: reads the (restored) data position at its first batch
        self.history: list[dict[str, float]] = []
        self.first_loss: float | None = None
        self.final_loss: float | None = None
        self.last_saved: Path | None = None
        self.samples = 0  # over all ranks, since this process started
        self._window: dict[str, list[float]] = {}  # per-key values since the last metrics row
        self._since_ckpt: list[float] = []  # losses since the last checkpoint (its keep_top_k metric)
        self._lowest_loss: float | None = None  # lowest and first logged mean loss (divergence check)
        self._first_row_loss: float | None = None
        self._samples_logged = 0
        self._t0 = self._t_log = time.perf_counter()

    def restore(self, path: Path) -> None:
        """Continue the run saved at ``path``: its step, data position, EMA, optimizer, schedule and RNG
        streams (its weights went into the model in ``__init__``, before wrapping)."""
        state = ckpt.load_train_state(path)
        self.start_step = self.step_num = int(state["step"])
        self.batches.epoch, self.batches.offset = int(state["data_epoch"]), int(state["data_offset"])
        log.info("resuming from %s at step %d", Path(path).resolve(), self.start_step)
        ema_file = ckpt.resolve_checkpoint(path) / ckpt.EMA_FILE
        if self.ema is not None and ema_file.is_file():
            from safetensors.torch import load_file

            self.ema.load(load_file(str(ema_file)), self.info.device)
            self.ema.num_updates = int(state["ema_updates"])
        _load_optim_state(self.model, self.opt, state["optimizer"], self._param_names())
        self.sched.load_state_dict(state["scheduler"])
        rngs = state["rng"]
        if len(rngs) == self.info.world_size:
            set_rng_state(rngs[self.info.rank])
        else:  # a different world size cannot continue the same random streams
            seed_all(rank_seed(self.cfg.seed + self.start_step, self.info))

    def _param_names(self) -> list[str]:
        """Names of ``self.params`` in order (what the optimizer's integer ids stand for)."""
        return [
            strip_prefixes({n: p}).popitem()[0] for n, p in self.model.named_parameters() if p.requires_grad
        ]

    def step(self) -> StepStats:
        """One optimizer step over ``grad_accum`` micro-batches (gradients all-reduced on the last)."""
        cfg, model = self.cfg, self.model
        self.opt.zero_grad(set_to_none=True)
        loss_sum, infos = 0.0, {}
        for micro in range(cfg.grad_accum):
            batch = to_device(next(self.data), self.info.device)
            n = batch_len(batch, cfg.batch_size)
            with no_sync(model, sync=micro == cfg.grad_accum - 1):
                with self.autocast:
                    loss, step_info = self.loss_fn(model, batch)
                if not torch.isfinite(loss.detach()):
                    raise GevrmError(
                        f"training loss is {loss.item()} at step {self.step_num + 1}; lower train.lr "
                        "(or set train.grad_clip) and check the data"
                    )
                (loss / cfg.grad_accum).backward()
            loss_sum += float(loss.detach()) / cfg.grad_accum
            for k, v in (step_info or {}).items():
                infos[k] = infos.get(k, 0.0) + float(v) / cfg.grad_accum
            self.samples += n * self.info.world_size
        grad_norm = None
        if cfg.grad_clip is not None:
            if is_fsdp(model):
                grad_norm = clip_grad_norm(self.params, cfg.grad_clip)
            else:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip))
        lr = self.opt.param_groups[0]["lr"]
        self.opt.step()
        self.sched.step()
        if self.ema is not None:
            self.ema.update(model)
        self.step_num += 1
        return StepStats(loss_sum, infos, lr, grad_norm)

    def log(self, stats: StepStats) -> None:
        """The progress bar every step; a metrics row (means over ranks) every ``log_every`` steps, at
        the first step of this process and at the last."""
        step = self.step_num
        if self.first_loss is None:
            self.first_loss = stats.loss
        self.final_loss = stats.loss
        self._since_ckpt.append(stats.loss)
        for k, v in {"loss": stats.loss, **stats.infos}.items():
            self._window.setdefault(k, []).append(v)
        now = time.perf_counter()
        self.bar.advance(1, loss=stats.loss, samples_s=round(self.samples / max(now - self._t0, 1e-9), 1))
        if not (step % self.cfg.log_every == 0 or step == self.end_step or step == self.start_step + 1):
            return
        row: dict[str, float] = {"step": step}
        for k, vals in self._window.items():
            row[k] = all_reduce_mean(sum(vals) / len(vals), self.info)
        row["lr"] = stats.lr
        if stats.grad_norm is not None:
            row["grad_norm"] = stats.grad_norm
        row["samples_per_s"] = (self.samples - self._samples_logged) / max(now - self._t_log, 1e-9)
        row["elapsed_s"] = now - self._t0
        self.history.append(row)
        self.metrics.write(row)
        self._window, self._t_log, self._samples_logged = {}, now, self.samples
        self._check_divergence(row["loss"])
        if self._first_row_loss is None:
            self._first_row_loss = row["loss"]
        self._lowest_loss = row["loss"] if self._lowest_loss is None else min(self._lowest_loss, row["loss"])

    def _check_divergence(self, loss: float) -> None:
        """Raise when a mean loss (the same on every rank: all-reduced) blew up: over divergence_factor x
        the lowest logged one and above the first (worse than untrained; a loss that fell to ~0 may
        bounce by orders of magnitude without diverging). Raised before saving, so no checkpoint of the
        blown-up weights replaces the good ones."""
        f, low, first = self.cfg.divergence_factor, self._lowest_loss, self._first_row_loss
        if f is None or low is None or first is None or low <= 0 or loss <= max(f * low, first):
            return
        kept = f"; the checkpoint before it is kept ({self.last_saved})" if self.last_saved else ""
        raise GevrmError(
            f"training diverged at step {self.step_num}: mean loss {loss:.4g} is over {f:g}x the lowest so far "
            f"({low:.4g}) and above the first ({first:.4g}){kept}; lower train.lr "
            "(or set train.divergence_factor=null to go on)"
        )

    def checkpoint(self) -> None:
        """Save ``checkpoints/{step}`` and point ``last`` at it. Every rank takes part (the state
        gathers are collective); rank 0 writes."""
        losses, self._since_ckpt = self._since_ckpt, []
        metric = all_reduce_mean(sum(losses) / len(losses), self.info) if losses else None
        if metric is not None:
            self._check_divergence(metric)
        model_sd = _model_state(self.model)
        shadow = self.ema.full_shadow() if self.ema else None  # collective under FSDP
        train_state = {
            "step": self.step_num,
            "optimizer": _optim_state(self.model, self.opt),
            "scheduler": self.sched.state_dict(),
            "rng": gather_rng(self.info),
            "data_epoch": self.batches.epoch,
            "data_offset": self.batches.offset,
            "ema_updates": self.ema.num_updates if self.ema else 0,
        }
        if self.info.is_main:
            self.last_saved = ckpt.save_checkpoint(
                self.out / "checkpoints",
                self.step_num,
                model_sd,
                self.run_config,
                train_state,
                ema_state=self.ema.tracked_state(model_sd, shadow) if self.ema else None,
                metric=metric,
                keep_last=self.cfg.keep_last,
                keep_top_k=self.cfg.keep_top_k,
            )
            if self.evaluate is not None:
                self._evaluate(model_sd, shadow)
        barrier(self.info)

    def _evaluate(
        self, model_sd: dict[str, torch.Tensor], shadow: dict[str, torch.Tensor] | None = None
    ) -> None:
        """``evaluate`` on the weights just saved (the EMA's, as sampling uses them); a metrics row."""
        model = copy.deepcopy(self.base)
        if self.ema is not None:
            model.load_state_dict(self.ema.state_dict(model_sd, shadow))
        row = {"step": self.step_num, **self.evaluate(model)}  # type: ignore[misc]
        self.history.append(row)
        self.metrics.write(row)

    def fit(self) -> TrainResult:
        """Train until ``cfg.steps`` (or ``cfg.stop_after``), checkpointing every ``ckpt_every`` and at the end."""
        self.bar.start(self.cfg.steps, "train")
        if self.start_step:
            self.bar.advance(self.start_step)
        self._t0 = self._t_log = time.perf_counter()
        self.model.train()
        while self.step_num < self.end_step:
            stats = self.step()
            self.log(stats)
            if self.step_num % self.cfg.ckpt_every == 0 or self.step_num == self.end_step:
                self.checkpoint()
        return self.result()

    def result(self) -> TrainResult:
        elapsed = time.perf_counter() - self._t0
        last = self.last_saved
        if last is None and (self.out / "checkpoints" / ckpt.LAST).exists():
            last = self.out / "checkpoints" / ckpt.LAST
        return TrainResult(
            out=str(self.out),
            checkpoint=str(last) if last else None,
            steps=self.step_num,
            start_step=self.start_step,
            first_loss=self.first_loss,
            final_loss=self.final_loss,
            samples_per_s=self.samples / max(elapsed, 1e-9),
            elapsed_s=elapsed,
            world_size=self.info.world_size,
            history=self.history,
        )


def train(
    model: nn.Module, loss_fn: LossFn, data: Dataset | DataLoader, cfg: TrainConfig, **kwargs: Any
) -> TrainResult:
    """Train ``model`` for ``cfg.steps`` optimizer steps; checkpoints and metrics go to ``cfg.out``.
    Keyword arguments are :class:`Trainer`'s (``config``, ``collate_fn``, ``progress``, ``info``,
    ``evaluate``: run on rank 0 after each checkpoint with its weights, its numbers a metrics row)."""
    return Trainer(model, loss_fn, data, cfg, **kwargs).fit()
