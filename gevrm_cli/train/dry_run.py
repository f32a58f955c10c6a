"""`gevrm train planner|policy --dry-run`: what a recipe costs in GPU memory and disk, before a GPU runs it.

    report = planner_dry_run(cfg, gpus=8)      # cfg: PlannerTrainConfig from the recipe (no data read)
    report = policy_dry_run(cfg, gpus=8)       # cfg: PolicyTrainConfig

Parameters, optimizer, EMA and checkpoint bytes come from the model built on the meta device (no
weights allocated); activations from one forward at the recipe's shapes on fake tensors
(train/activations.py, checked against measured CPU peaks by tests/train/test_dry_run.py).

Per-GPU memory models the wrapping train/distributed.py does today: DDP (fp32 weights, gradients,
DDP's gradient buckets, Adam, EMA on every rank) and FSDP (``fully_shard`` per STDiT block, ZeRO-2:
``reshard_after_forward=False``): parameters unsharded from forward to backward, the frozen VAE
replicated outside every unit, gradients unsharded at most whole (an upper bound: each block's is freed
once reduce-scattered), Adam and the fp32 EMA sharded 1/N. Not
counted: the VAE's no-grad encode of each clip (absent with `gevrm encode` latents), the CUDA context
(~0.5 GiB), allocator fragmentation and NCCL buffers.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from gevrm_cli.train.activations import policy_activations, stdit_activations, with_placeholder_stats

if TYPE_CHECKING:
    from gevrm_cli.models.planner import TextConfig
    from gevrm_cli.train.config import TrainConfig
    from gevrm_cli.train.planner import PlannerTrainConfig
    from gevrm_cli.train.policy import PolicyTrainConfig

GIB = 1024**3
GPU_GIB = 79
"""What an 80 GB H100/A100 leaves for tensors (79.6 GiB, less the CUDA context) in the report's fits line."""
T5_XXL = {"d_model": 4096, "d_ff": 10240, "num_layers": 24, "num_heads": 64, "d_kv": 64, "vocab_size": 32128}
"""DeepFloyd/t5-v1_1-xxl's encoder (config.json), used when ``text.t5_path`` is not on this machine."""


# --- parameters and state ------------------------------------------------------------------------


@dataclasses.dataclass
class ParamCount:
    trainable: int = 0
    frozen: int = 0
    buffers: int = 0
    """Persistent buffers (in the state dict: the null caption, running counters, the SA queue)."""
    state_bytes: int = 0
    """Bytes of the full state dict (model.safetensors)."""

    @property
    def total(self) -> int:
        return self.trainable + self.frozen


def count_params(module: nn.Module) -> ParamCount:
    """Counts of a (meta) module: trainable/frozen parameters, persistent buffers, state-dict bytes."""
    out = ParamCount()
    for p in module.parameters():
        if p.requires_grad:
            out.trainable += p.numel()
        else:
            out.frozen += p.numel()
    param_ids = {id(p) for p in module.parameters()}
    state = module.state_dict(keep_vars=True)
    out.buffers = sum(v.numel() for v in state.values() if id(v) not in param_ids)
    out.state_bytes = sum(v.numel() * v.element_size() for v in state.values())
    return out


def t5_params(t5_path: str | None) -> tuple[int, str]:
    """Parameters of a T5 (gated-GELU v1.1) encoder from its config.json, or T5-v1.1-XXL's; and the source."""
    cfg, source = dict(T5_XXL), "t5-v1_1-xxl (config not on this machine)"
    if t5_path and (Path(t5_path) / "config.json").is_file():
        cfg.update(json.loads((Path(t5_path) / "config.json").read_text()))
        source = str(Path(t5_path) / "config.json")
    d, ff, inner = cfg["d_model"], cfg["d_ff"], cfg["num_heads"] * cfg["d_kv"]
    per_layer = 4 * d * inner + 3 * d * ff + 2 * d  # q, k, v, o; wi_0, wi_1, wo; two RMSNorms
    rel_bias = cfg.get("relative_attention_num_buckets", 32) * cfg["num_heads"]
    return cfg["vocab_size"] * d + cfg["num_layers"] * per_layer + rel_bias + d, source


# --- the report ----------------------------------------------------------------------------------


def _per_gpu(params: ParamCount, act: int, gpus: int) -> dict[str, dict[str, int]]:
    """Peak bytes per GPU (the backward pass) under DDP and under FSDP (per-block ZeRO-2 units)."""
    w_all, tr = params.state_bytes, 4 * params.trainable  # fp32 master weights, fp32 grads
    ddp = {
        "weights": w_all,
        "gradients": tr,
        "ddp_buckets": tr if gpus > 1 else 0,  # gradient_as_bucket_view=False: a second fp32 copy
        "adam": 2 * tr,
        "ema": tr,
        "activations": act,
    }
    fsdp = {
        "weights": w_all + tr // gpus,  # unsharded from forward to backward + the trainable shard
        "gradients": tr + tr // gpus,  # upper bound: unsharded block gradients, then their shards
        "adam": 2 * tr // gpus,
        "ema": tr // gpus,  # EMA.shadow: this rank's shards only (gathered at checkpoint time)
        "activations": act,
    }
    for d in (ddp, fsdp):
        d["total"] = sum(d.values())
    return {"ddp": ddp, "fsdp": fsdp}


def _state_bytes(p: ParamCount, train: TrainConfig) -> dict[str, int]:
    """Bytes of fp32 weights, gradients, Adam's two moments and the EMA shadow (trainable tensors only)."""
    return {
        "weights_fp32": p.state_bytes,
        "gradients_fp32": 4 * p.trainable,
        "adam": 8 * p.trainable,
        "ema_fp32": 4 * p.trainable if train.ema_decay is not None else 0,
    }


def _checkpoint(params: ParamCount, train: TrainConfig) -> dict[str, Any]:
    """On-disk bytes of one checkpoint folder (checkpoint.save_checkpoint) and of the run's kept ones."""
    ema = 4 * params.trainable if train.ema_decay is not None else 0  # EMA-tracked tensors only (fp32)
    adam = 8 * params.trainable  # exp_avg + exp_avg_sq, fp32
    one = params.state_bytes + ema + adam
    kept = train.keep_last + train.keep_top_k
    return {
        "model.safetensors": params.state_bytes,
        "ema.safetensors": ema,
        "train_state.pt": adam,
        "per_checkpoint": one,
        "every_steps": train.ckpt_every,
        "kept": kept,
        "disk": one * kept,
        "written_per_1000_steps": one * math.ceil(1000 / train.ckpt_every),
    }


def _batch(train: TrainConfig, gpus: int) -> dict[str, int]:
    return {
        "per_process": train.batch_size,
        "grad_accum": train.grad_accum,
        "global": train.batch_size * train.grad_accum * gpus,
    }


def _t5_placement(text: TextConfig) -> tuple[dict[str, Any], str]:
    """Where the planner's text encoder lives in training (train.planner.prepare_text_cache), and its size."""
    if text.kind != "t5":
        return {"kind": text.kind}, "none: the built-in hashed text encoder"
    n, source = t5_params(text.t5_path)
    device, dtype = str(text.device), str(text.dtype)
    on_gpu = device != "cpu"  # auto is cuda:LOCAL_RANK on a GPU machine
    dtype = dtype if dtype != "auto" else ("bf16" if on_gpu else "fp32")
    size = n * (4 if dtype == "fp32" else 2)
    info = {"kind": "t5", "params": n, "config": source, "device": device, "dtype": dtype, "bytes": size}
    where = (
        f"rank 0 only, before step 1, on {'its GPU' if on_gpu else 'the CPU'} ({dtype}, {size / GIB:.1f} GiB): "
        "it encodes each instruction once into the run's text_cache.safetensors and is dropped; the other "
        "ranks, the steps, --resume and eval read that file, so T5 is not in the per-GPU figures"
    )
    return info, where


def planner_dry_run(cfg: PlannerTrainConfig, gpus: int = 1) -> dict[str, Any]:
    """The dry-run report of a `gevrm train planner` recipe (``PlannerTrainConfig``) on ``gpus`` GPUs."""
    from gevrm_cli.models.stdit import STDiT3
    from gevrm_cli.models.vae3d import VideoAutoencoder, check_frame_count

    pcfg = cfg.planner
    with torch.device("meta"):
        vae = VideoAutoencoder(pcfg.vae).requires_grad_(False)
        stdit = STDiT3(pcfg.stdit)
    p_vae, p_stdit = count_params(vae), count_params(stdit)
    both = ParamCount(
        trainable=p_stdit.trainable,
        frozen=p_stdit.frozen + p_vae.total,
        buffers=p_stdit.buffers + p_vae.buffers,
        state_bytes=p_stdit.state_bytes + p_vae.state_bytes,
    )
    mf = pcfg.vae.micro_frame_size
    t_lat = check_frame_count(cfg.clips.frames, "clips.frames", mf)
    d = pcfg.vae.spatial_downsample
    latent = (pcfg.vae.latent_channels, t_lat, cfg.clips.size // d, cfg.clips.size // d)
    cond = min(pcfg.masks.condition_latents, default=0)
    train = cfg.train.per_process(gpus)  # global_batch_size -> per-process batch, as the trainer does
    precision = train.precision
    act = stdit_activations(pcfg.stdit, train.batch_size, latent, pcfg.text.max_length, cond, precision)
    pt, ph, pw = pcfg.stdit.patch_size
    tokens = -(-latent[1] // pt) * -(-latent[2] // ph) * -(-latent[3] // pw)
    uses_ckpt = bool(pcfg.stdit.grad_checkpoint)
    act_used = act.checkpointed if uses_ckpt and act.checkpointed is not None else act.saved

    t5, t5_where = _t5_placement(pcfg.text)
    report = {
        "stage": "planner",
        "gpus": gpus,
        "precision": precision,
        "batch": _batch(train, gpus),
        "shapes": {
            "clip": f"{cfg.clips.frames} frames x {cfg.clips.size}x{cfg.clips.size} px",
            "latents": "x".join(str(v) for v in latent),
            "tokens_per_sample": tokens,
            "caption_tokens": pcfg.text.max_length,
            "condition_latents": cond,
        },
        "parameters": {
            "stdit_trainable": p_stdit.trainable,
            "stdit_frozen": p_stdit.frozen,
            "vae_frozen": p_vae.total,
            "buffers": both.buffers,
            "total": both.total,
        },
        "state_bytes": _state_bytes(both, train),
        "checkpoint": _checkpoint(both, train),
        "activations": {
            "without_checkpointing": act.saved,
            "with_checkpointing": act.checkpointed,
            "recipe_uses": "with" if uses_ckpt else "without",
            "per_sample_without": act.saved // train.batch_size,
        },
        "per_gpu": _per_gpu(both, act_used, gpus),
        "placement": {
            "t5": t5_where,
            "vae": (
                "inside the planner module on every rank's GPU: fp32, frozen, replicated under DDP and "
                "FSDP (in no FSDP unit); encodes each clip under no_grad unless --data is "
                "`gevrm encode` latents"
            ),
        },
        "t5": t5,
    }
    return _finish(report, gpus)


def policy_dry_run(cfg: PolicyTrainConfig, gpus: int = 1) -> dict[str, Any]:
    """The dry-run report of a `gevrm train policy` recipe (``PolicyTrainConfig``) on ``gpus`` GPUs."""
    from gevrm_cli.policies.gevrm.factory import build_policy_model

    model_cfg = with_placeholder_stats(cfg.model)
    with torch.device("meta"):
        model = build_policy_model(model_cfg)
    p = count_params(model)
    parts = {n: count_params(m).total for n, m in model.named_children() if any(True for _ in m.parameters())}
    train = cfg.train.per_process(gpus)  # global_batch_size -> per-process batch, as the trainer does
    precision = train.precision
    act = policy_activations(model_cfg, train.batch_size, precision)
    s = model_cfg.image_size
    report = {
        "stage": "policy",
        "gpus": gpus,
        "precision": precision,
        "batch": _batch(train, gpus),
        "shapes": {
            "images": f"2 x 3x{s}x{s} (obs, goal)",
            "actions": f"{model_cfg.horizon}x{model_cfg.action_dim}",
        },
        "parameters": {
            **parts,
            "trainable": p.trainable,
            "frozen": p.frozen,
            "buffers": p.buffers,
            "total": p.total,
        },
        "state_bytes": _state_bytes(p, train),
        "checkpoint": _checkpoint(p, train),
        "activations": {
            "without_checkpointing": act.saved,
            "with_checkpointing": None,  # the policy has no checkpointed blocks
            "recipe_uses": "without",
            "per_sample_without": act.saved // train.batch_size,
        },
        "per_gpu": _per_gpu(p, act.saved, gpus),
        "placement": {"t5": "not used by the policy", "vae": "not used by the policy"},
    }
    return _finish(report, gpus)


def _finish(report: dict[str, Any], gpus: int) -> dict[str, Any]:
    report["fits"] = {k: v["total"] <= GPU_GIB * GIB for k, v in report["per_gpu"].items()}
    report["assumes"] = (
        f"{gpus} process(es), one per GPU; train/distributed.py's wrapping (DDP, or FSDP fully_shard per "
        "STDiT block, ZeRO-2); activations traced with CPU kernels on fake tensors; VAE encode, CUDA context and "
        "fragmentation not counted"
    )
    return report


def human(n: float | None) -> str:
    """Bytes as GiB/MiB for the text report."""
    if n is None:
        return "n/a"
    return f"{n / GIB:.2f} GiB" if abs(n) >= GIB / 10 else f"{n / 1024**2:.1f} MiB"


def text_sections(report: dict[str, Any]) -> list[tuple[str, dict[str, str]]]:
    """The report as titled key/value sections (bytes in GiB, counts with separators) for the console."""
    counts = {"every_steps", "kept"}  # the integers of byte sections that are not bytes

    def fmt(v: Any, as_bytes: bool) -> str:
        if isinstance(v, bool) or not isinstance(v, int):
            return human(v) if v is None and as_bytes else str(v)
        return human(v) if as_bytes else f"{v:,}"

    head = {k: str(report[k]) for k in ("stage", "gpus", "precision")}
    head |= {f"batch {k}": str(v) for k, v in report["batch"].items()}
    sections: list[tuple[str, dict[str, str]]] = [("dry run", head)]
    for name in ("shapes", "parameters", "state_bytes", "checkpoint", "activations"):
        in_bytes = name not in ("shapes", "parameters")
        sections.append((name, {k: fmt(v, in_bytes and k not in counts) for k, v in report[name].items()}))
    for mode, rows in report["per_gpu"].items():
        fits = "fits" if report["fits"][mode] else "does NOT fit"
        sections.append(
            (f"per GPU, {mode.upper()} ({fits} {GPU_GIB} GiB)", {k: fmt(v, True) for k, v in rows.items()})
        )
    sections.append(("placement", dict(report["placement"]) | {"assumes": report["assumes"]}))
    return sections


__all__ = [
    "ParamCount",
    "count_params",
    "planner_dry_run",
    "policy_dry_run",
    "t5_params",
    "text_sections",
]
