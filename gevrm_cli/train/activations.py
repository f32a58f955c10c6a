"""What autograd keeps from a training forward to its backward, traced at full size without computing.

    trace = stdit_activations(stdit_cfg, batch=6, latent_shape=(4, 15, 32, 32), caption_tokens=300,
                              condition_latents=2, precision="bf16")
    trace.saved, trace.checkpointed      # bytes without / with STDiT3's per-block checkpointing

The model runs once under ``FakeTensorMode`` (shapes only, no FLOPs, no memory) with a saved-tensors
hook summing what autograd saves (each storage once, parameters excluded). Fake CPU tensors rather
than meta ones: they dispatch as CPU tensors do, so attention takes the flash kernel (out +
logsumexp saved, as on a GPU; meta takes the math path and saves the N×N weights) and CPU autocast
casts to bf16 as the trainer's autocast does. With activation checkpointing (non-reentrant, per
block) the estimate is what stays outside the blocks + every block's input + the larger of the
largest block's saved tensors (recomputed one block at a time in the backward pass) and the weight
casts autocast caches for the whole forward.

tests/train/test_dry_run.py checks these figures against the CPU allocator's measured peak (torch
profiler memory events) of scaled-down STDiT and policy runs, within 25 %.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

if TYPE_CHECKING:
    from gevrm_cli.models.stdit import STDiTConfig
    from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig


@dataclasses.dataclass
class ActivationTrace:
    """Bytes autograd keeps from one training forward to its backward."""

    saved: int
    """Without activation checkpointing: every saved tensor."""
    outside: int
    """Of which saved outside the checkpoint units (embeddings, final layer, loss)."""
    unit_inputs: int
    """Inputs of the checkpoint units: what non-reentrant checkpointing keeps per unit."""
    largest_unit: int
    """Saved bytes of the largest unit: what its recompute holds in the backward pass."""
    unit_casts: int
    """Autocast's bf16 copies of the units' weights, cached for the whole forward (checkpointed too)."""
    units: int
    """Checkpoint units seen (STDiT3 blocks; 0 = the model cannot checkpoint)."""

    @property
    def checkpointed(self) -> int | None:
        """With activation checkpointing (None when the model has no checkpoint units)."""
        if not self.units:
            return None
        # backward: one unit recomputed at a time; forward: every unit's cached weight casts at once
        return self.outside + self.unit_inputs + max(self.largest_unit, self.unit_casts)


def _storage_id(t: torch.Tensor) -> int:
    return t.untyped_storage()._cdata  # the StorageImpl pointer: one id per storage, views included


def trace_saved_bytes(
    model: nn.Module,
    run: Callable[[], Any],
    units: tuple[type[nn.Module], ...] = (),
    precision: str = "fp32",
) -> ActivationTrace:
    """Run ``run()`` (a training forward of ``model``) under autocast as the trainer does and sum the
    tensors autograd saves, attributing each to the ``units`` module it was first saved in."""
    params = {_storage_id(p) for p in model.parameters()} | {_storage_id(b) for b in model.buffers()}
    weight_shapes = {tuple(p.shape) for p in model.parameters() if p.requires_grad and p.ndim > 1}
    weight_shapes |= {s[::-1] for s in weight_shapes if len(s) == 2}  # linear saves its weight transposed
    seen: dict[int, tuple[int, int | None]] = {}
    casts = [0]
    current: list[int | None] = [None]
    inputs: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        sid = _storage_id(t)
        if sid not in params and sid not in seen:
            seen[sid] = (t.untyped_storage().nbytes(), current[0])
            if current[0] is not None and t.dtype != torch.float32 and tuple(t.shape) in weight_shapes:
                casts[0] += t.untyped_storage().nbytes()  # a weight autocast cast to bf16
        return t

    hooks = []
    for i, mod in enumerate(m for m in model.modules() if isinstance(m, units)):

        def pre(_m: nn.Module, args: tuple[Any, ...], i: int = i) -> None:
            current[0] = i
            inputs[i] = args[0].untyped_storage().nbytes()

        def post(_m: nn.Module, _args: tuple[Any, ...], _out: Any) -> None:
            current[0] = None

        hooks += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")
    try:
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), autocast:
            run()
    finally:
        for h in hooks:
            h.remove()
    per_unit: dict[int, int] = {}
    for nbytes, unit in seen.values():
        if unit is not None:
            per_unit[unit] = per_unit.get(unit, 0) + nbytes
    total = sum(n for n, _ in seen.values())
    return ActivationTrace(
        saved=total,
        outside=total - sum(per_unit.values()),
        unit_inputs=sum(inputs.values()),
        largest_unit=max(per_unit.values(), default=0),
        unit_casts=casts[0],
        units=len(inputs),
    )


def _fake_mode() -> Any:
    from torch._subclasses.fake_tensor import FakeTensorMode

    return FakeTensorMode()


def stdit_activations(
    stdit_cfg: STDiTConfig,
    batch: int,
    latent_shape: tuple[int, int, int, int],
    caption_tokens: int,
    condition_latents: int = 0,
    precision: str = "fp32",
) -> ActivationTrace:
    """Saved bytes of one STDiT3 training forward on ``batch`` latents (C, T, h, w) with a
    ``caption_tokens``-token caption, the first ``condition_latents`` latents clean (x_mask)."""
    from gevrm_cli.models.stdit import STDiT3, STDiT3Block

    # traced whole: the per-block figures give the checkpointed estimate
    cfg = dataclasses.replace(stdit_cfg, grad_checkpoint=False)
    c, t, h, w = latent_shape
    with _fake_mode():
        model = STDiT3(cfg).train()
        x = torch.randn(batch, c, t, h, w)
        y = torch.randn(batch, caption_tokens, cfg.caption_channels)
        y_mask = torch.ones(batch, caption_tokens, dtype=torch.bool)
        x_mask = torch.ones(batch, t, dtype=torch.bool)
        x_mask[:, :condition_latents] = False
        timestep = torch.full((batch,), 500.0)
        fps = torch.full((batch,), 30.0)
        y_drop = torch.zeros(batch, dtype=torch.bool)

        def run() -> torch.Tensor:
            out = model(x, timestep, y, y_mask, fps, x_mask=x_mask, y_drop=y_drop)
            return out[:, :c].float().square().mean()  # the flow loss: MSE on the velocity channels

        return trace_saved_bytes(model, run, (STDiT3Block,), precision)


def policy_activations(model_cfg: PolicyModelConfig, batch: int, precision: str = "fp32") -> ActivationTrace:
    """Saved bytes of one policy training forward (both encoders, alignment, action head)."""
    from gevrm_cli.policies.gevrm.configuration import lowdim_dim
    from gevrm_cli.policies.gevrm.factory import build_policy_model

    model_cfg = with_placeholder_stats(model_cfg)
    mode = _fake_mode()
    with mode:
        model = build_policy_model(model_cfg).train()
    # step counters are read as Python ints (alignment's freeze and queue): fake constants keep them known
    for mod in model.modules():
        for name, b in list(mod._buffers.items()):
            if b is not None and b.ndim == 0 and not b.is_floating_point():
                real = torch.zeros((), dtype=b.dtype)
                mod._buffers[name] = mode.fake_tensor_converter.from_real_tensor(
                    mode, real, make_constant=True
                )
    with mode:
        s = model_cfg.image_size
        images = model_cfg.uses_images
        obs = torch.rand(batch, 3, s, s) if images else None
        goal = torch.rand(batch, 3, s, s) if images else None
        actions = torch.rand(batch, model_cfg.horizon, model_cfg.action_dim)
        n_low = lowdim_dim(model_cfg.lowdim)
        lowdim = torch.rand(batch, n_low) if n_low else None
        w = model_cfg.wrist_size
        wrist = torch.rand(batch, 3, w, w) if model_cfg.wrist_camera else None

        def run() -> Any:
            return model(obs, goal, actions, lowdim=lowdim, wrist=wrist)

        return trace_saved_bytes(model, run, (), precision)


def with_placeholder_stats(model_cfg: PolicyModelConfig) -> PolicyModelConfig:
    """Normalisation stats come from the dataset; shapes need only their length."""
    if model_cfg.action_norm == "normal" and model_cfg.action_mean is None:
        a = model_cfg.action_dim
        model_cfg = dataclasses.replace(model_cfg, action_mean=[0.0] * a, action_std=[1.0] * a)
    return model_cfg


__all__ = [
    "ActivationTrace",
    "policy_activations",
    "stdit_activations",
    "trace_saved_bytes",
    "with_placeholder_stats",
]
