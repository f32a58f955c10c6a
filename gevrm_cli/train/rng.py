"""Save and restore every random stream a training step may draw from (torch, CUDA, numpy, python),
so a resumed run continues bit for bit. States are tensors and plain containers (``weights_only`` loads)."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch

from gevrm_cli.train.distributed import DistInfo


def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np_state[1].astype(np.int64)),
        "numpy_rest": [int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    rest = state["numpy_rest"]
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), rest[0], rest[1], rest[2]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def gather_rng(info: DistInfo) -> list[dict[str, Any]]:
    mine = rng_state()
    if not info.distributed:
        return [mine]
    import torch.distributed as dist

    everyone: list[Any] = [None] * info.world_size
    dist.all_gather_object(everyone, mine)  # in-job pickling between our own processes
    return everyone


def seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
