"""Worker for the 2-process gloo DDP test (spawned by torch.multiprocessing; kept importable)."""

from __future__ import annotations

import os

import torch


def toy_data(n: int = 16) -> torch.utils.data.TensorDataset:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 3, generator=g)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5]]) + 0.3
    return torch.utils.data.TensorDataset(x, y)


def mse(model: torch.nn.Module, batch: list[torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    x, y = batch
    return torch.nn.functional.mse_loss(model(x), y), {}


def torchrun_env(rank: int, world: int, port: int) -> dict[str, str]:
    """The variables torchrun sets for one process."""
    return {
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
        "RANK": str(rank),
        "WORLD_SIZE": str(world),
        "LOCAL_RANK": str(rank),
    }


def run(rank: int, world: int, port: int, out: str, batch_size: int, set_env: bool = True) -> None:
    from gevrm_cli.train.trainer import TrainConfig, train

    if set_env:  # in a spawned child; the test process sets them with monkeypatch instead
        os.environ.update(torchrun_env(rank, world, port))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    cfg = TrainConfig(steps=3, batch_size=batch_size, lr=0.05, grad_clip=None, device="cpu", out=out, seed=1)
    try:
        train(model, mse, toy_data(), cfg)
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
        torch.set_num_threads(threads)
