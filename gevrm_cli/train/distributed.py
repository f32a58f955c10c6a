"""torchrun support for the common trainer: process group, per-rank device and seed, DDP/FSDP wrapping.

Runs the same on one CPU process, under ``torchrun --nproc_per_node N`` on CPU (gloo) and on GPUs
(nccl). Only rank 0 logs and writes files (DiT's ``create_logger`` convention, docs/conventions.md §13).

    info = setup_distributed("auto")
    model = wrap_model(model, info, sharding="ddp")
    ...
    state = unwrap_model(model).state_dict()
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import warnings
from collections.abc import Iterator
from typing import Literal

import torch
import torch.distributed as dist
from torch import nn

from gevrm_cli.errors import ConfigError
from gevrm_cli.utils import resolve_device

log = logging.getLogger(__name__)

Sharding = Literal["ddp", "fsdp"]


@dataclasses.dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> DistInfo:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1 (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return DistInfo(device=dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
    else:
        backend = dist.get_backend()
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=dev, backend=backend)


def is_main_process() -> bool:
    """True unless this is a torchrun worker with RANK > 0 (for CLI output: only rank 0 prints)."""
    return int(os.environ.get("RANK", "0")) == 0


def rank_seed(seed: int, info: DistInfo) -> int:
    """Per-rank seed ``seed * world_size + rank`` (DiT's train.py), so ranks draw different noise."""
    return seed * info.world_size + info.rank


def wrap_model(model: nn.Module, info: DistInfo, sharding: Sharding = "ddp") -> nn.Module:
    """DDP (default) or FSDP for multi-process runs; the bare module for one process.

    FSDP is torch's ``fully_shard`` applied in place to ``model.fsdp_units()`` (per block, then the
    module that holds the rest; the whole model where it defines none): what no unit holds (the
    planner's frozen VAE) stays a replicated plain module, so it is neither gathered nor reduced.
    """
    if sharding == "fsdp":
        return _fully_shard(model, info)
    if not info.distributed:
        return model
    if any(p.requires_grad for p in model.parameters()):
        dev_ids = [info.device.index] if info.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(model, device_ids=dev_ids)
    return model


def _fully_shard(model: nn.Module, info: DistInfo) -> nn.Module:
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard
    from torch.distributed.tensor import DTensor

    if info.device.type != "cuda" and not info.distributed:
        raise ConfigError(
            "train.sharding", "fsdp", "FSDP on CPU needs torchrun with >= 2 processes (gloo); else use ddp"
        )
    if not dist.is_initialized():
        # A one-GPU FSDP run still needs a process group.
        os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
        os.environ.setdefault("MASTER_PORT", "29517")
        dist.init_process_group("nccl", rank=0, world_size=1)
    mesh = init_device_mesh(info.device.type, (info.world_size,))
    units = model.fsdp_units() if hasattr(model, "fsdp_units") else [model]
    # STDiT3 returns a slice (a view); the loss reads it out of place, so FSDP's warning is noise.
    warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")
    for unit in units:  # inner units first: fully_shard of a parent skips parameters already sharded
        # reshard_after_forward=False: ZeRO-2 as Open-Sora v1.2 (docs/opensora.md §7), now per block.
        fully_shard(unit, mesh=mesh, reshard_after_forward=False)
    loose = [n for n, p in model.named_parameters() if p.requires_grad and not isinstance(p, DTensor)]
    if loose:
        raise ConfigError("train.sharding", "fsdp", f"trainable {loose[0]} is in no fsdp_units() unit")
    return model


def no_sync(model: nn.Module, sync: bool) -> contextlib.AbstractContextManager[None]:
    """Skip the gradient all-reduce / reduce-scatter of a non-final micro-batch (DDP and FSDP)."""
    if sync:
        return contextlib.nullcontext()
    if hasattr(model, "no_sync"):
        return model.no_sync()
    if is_fsdp(model):
        return _fsdp_no_sync(model)
    return contextlib.nullcontext()


@contextlib.contextmanager
def _fsdp_no_sync(model: nn.Module) -> Iterator[None]:
    units = _fsdp_modules(model)
    for u in units:
        u.set_requires_gradient_sync(False, recurse=False)
    try:
        yield
    finally:
        for u in units:
            u.set_requires_gradient_sync(True, recurse=False)


def clip_grad_norm(params: list[nn.Parameter], max_norm: float) -> float:
    """``clip_grad_norm_`` over all ranks' shards under FSDP (DTensor gradients); the total norm."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    if hasattr(norm, "full_tensor"):  # a DTensor under FSDP: the norm over every shard
        norm = norm.full_tensor()
    return float(norm)


def _fsdp_modules(model: nn.Module) -> list[nn.Module]:
    from torch.distributed.fsdp import FSDPModule

    return [m for m in model.modules() if isinstance(m, FSDPModule)]


def is_fsdp(model: nn.Module) -> bool:
    """True where ``wrap_model(..., "fsdp")`` sharded some unit of ``model``."""
    return bool(_fsdp_modules(model))


def unwrap_model(model: nn.Module) -> nn.Module:
    """Strip DDP (``.module``) and ``torch.compile`` (``._orig_mod``) wrappers, so state-dict keys
    never carry their prefixes (docs/conventions.md §6). FSDP models are returned as they are."""
    while True:
        if isinstance(model, nn.parallel.DistributedDataParallel):
            model = model.module
        elif hasattr(model, "_orig_mod") and isinstance(model._orig_mod, nn.Module):
            model = model._orig_mod
        else:
            return model


def all_reduce_mean(value: float, info: DistInfo) -> float:
    """Mean of a scalar over ranks (for logged losses); identity on one process."""
    if not info.distributed:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=info.device if info.backend == "nccl" else "cpu")
    dist.all_reduce(t)
    return float(t.item()) / info.world_size


def barrier(info: DistInfo) -> None:
    if info.distributed and dist.is_initialized():
        dist.barrier()
