"""fp32 EMA of the trainable parameters, as Open-Sora v1.2 keeps it (decay 0.99, updated every step)."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from gevrm_cli.checkpoint import strip_prefixes
from gevrm_cli.train.distributed import is_fsdp


class EMA:
    """fp32 exponential moving average of the trainable parameters (Open-Sora: decay 0.99, every step)."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        self.decay = decay
        self.num_updates = 0
        with _full_params(model):
            self.shadow = {
                n: p.detach().float().clone() for n, p in _named_trainable(model)
            }  # fp32 copy, initialised equal to the model

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.num_updates += 1
        if is_fsdp(model):  # gathered parameters are new tensors each time
            with _full_params(model):
                pairs = [(self.shadow[n], p) for n, p in _named_trainable(model)]
                self._lerp(pairs)
            return
        if getattr(self, "_pairs_of", None) is not model:
            self._pairs = [(self.shadow[n], p) for n, p in _named_trainable(model)]
            self._pairs_of = model
        self._lerp(self._pairs)

    def _lerp(self, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        shadows = [s for s, _ in pairs]
        params = [p.detach().float() for _, p in pairs]
        torch._foreach_lerp_(shadows, params, 1.0 - self.decay)  # s = d·s + (1-d)·p

    def state_dict(self, model_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A full state dict (loadable like model.safetensors): EMA values where tracked, the model's elsewhere."""
        out = dict(model_state)
        for n, v in self.shadow.items():
            if n in out:
                out[n] = v.to(out[n].dtype)
        return out

    def tracked_state(self, model_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """What ema.safetensors stores: the EMA values only, so frozen weights are not written twice."""
        return {n: v.to(model_state[n].dtype) for n, v in self.shadow.items() if n in model_state}

    def load(self, state: dict[str, torch.Tensor], device: torch.device) -> None:
        for n in self.shadow:
            if n in state:
                self.shadow[n] = state[n].to(device=device, dtype=torch.float32).clone()


def _named_trainable(model: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
    for n, p in model.named_parameters():
        if p.requires_grad:
            yield strip_prefixes({n: p}).popitem()[0], p


class _full_params:  # noqa: N801 - used as a context manager
    """Under FSDP, gather full parameters for the EMA (slow but simple); otherwise a no-op."""

    def __init__(self, model: nn.Module) -> None:
        self.model, self.ctx = model, None

    def __enter__(self) -> None:
        if is_fsdp(self.model):
            from torch.distributed.fsdp import FullyShardedDataParallel

            self.ctx = FullyShardedDataParallel.summon_full_params(self.model, writeback=False)
            self.ctx.__enter__()

    def __exit__(self, *exc: object) -> None:
        if self.ctx is not None:
            self.ctx.__exit__(*exc)
