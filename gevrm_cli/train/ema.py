"""fp32 EMA of the trainable parameters, as Open-Sora v1.2 keeps it (decay 0.99, updated every step).

Under FSDP (``fully_shard``: DTensor parameters) the shadow holds this rank's shards only and each
update is shard-local; ``full_shadow`` gathers it, at checkpoint time only.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from gevrm_cli.checkpoint import strip_prefixes


class EMA:
    """fp32 exponential moving average of the trainable parameters (Open-Sora: decay 0.99, every step)."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        self.decay = decay
        self.num_updates = 0
        self.shadow = {
            n: p.detach().float().clone() for n, p in _named_trainable(model)
        }  # fp32 copy, initialised equal to the model (a DTensor of local shards under FSDP)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.num_updates += 1
        if getattr(self, "_pairs_of", None) is not model:
            self._pairs = [(self.shadow[n], p) for n, p in _named_trainable(model)]
            self._pairs_of = model
        self._lerp(self._pairs)

    def _lerp(self, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        shadows = [_local(s) for s, _ in pairs]  # under FSDP: this rank's shards, no communication
        params = [_local(p.detach()).float() for _, p in pairs]
        torch._foreach_lerp_(shadows, params, 1.0 - self.decay)  # s = d·s + (1-d)·p

    def full_shadow(self) -> dict[str, torch.Tensor]:
        """The shadow as full tensors; under FSDP an all-gather to CPU (collective: every rank calls it)."""
        if not any(_is_dtensor(v) for v in self.shadow.values()):
            return self.shadow
        return {n: v.full_tensor().cpu() if _is_dtensor(v) else v for n, v in self.shadow.items()}

    def state_dict(
        self, model_state: dict[str, torch.Tensor], shadow: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """A full state dict (loadable like model.safetensors): EMA values where tracked, the model's elsewhere."""
        out = dict(model_state)
        for n, v in (self.shadow if shadow is None else shadow).items():
            if n in out:
                out[n] = v.to(out[n].dtype)
        return out

    def tracked_state(
        self, model_state: dict[str, torch.Tensor], shadow: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """What ema.safetensors stores: the EMA values only, so frozen weights are not written twice."""
        shadow = self.shadow if shadow is None else shadow
        return {n: v.to(model_state[n].dtype) for n, v in shadow.items() if n in model_state}

    def load(self, state: dict[str, torch.Tensor], device: torch.device) -> None:
        for n, old in self.shadow.items():
            if n in state:
                full = state[n].to(device=device, dtype=torch.float32)
                if _is_dtensor(old):  # keep this rank's shard of the full tensor
                    from torch.distributed.tensor import distribute_tensor

                    self.shadow[n] = distribute_tensor(full, old.device_mesh, old.placements)
                else:
                    self.shadow[n] = full.clone()


def _named_trainable(model: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
    for n, p in model.named_parameters():
        if p.requires_grad:
            yield strip_prefixes({n: p}).popitem()[0], p


def _is_dtensor(t: torch.Tensor) -> bool:
    from torch.distributed.tensor import DTensor

    return isinstance(t, DTensor)


def _local(t: torch.Tensor) -> torch.Tensor:
    return t.to_local() if _is_dtensor(t) else t
