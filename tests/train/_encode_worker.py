"""Worker for the 2-process gloo `gevrm encode` test (spawned by torch.multiprocessing; kept importable)."""

from __future__ import annotations

import os
from typing import Any

import torch

from ._ddp_worker import torchrun_env


def run(rank: int, world: int, port: int, cfg: Any, set_env: bool = True) -> None:
    """One rank of a sharded encode of ``cfg`` (an EncodeConfig)."""
    import torch.distributed as dist

    from gevrm_cli.train.encode import encode_latents

    if set_env:  # in a spawned child; the test process sets them with monkeypatch instead
        os.environ.update(torchrun_env(rank, world, port))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        encode_latents(cfg)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
        torch.set_num_threads(threads)
