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
    from gevrm_cli.train.config import TrainConfig
    from gevrm_cli.train.trainer import train

    if set_env:  # in a spawned child; the test process sets them with monkeypatch instead
        os.environ.update(torchrun_env(rank, world, port))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    cfg = TrainConfig(
        steps=3, batch_size=batch_size, lr=0.05, eps=1e-8, warmup_steps=0, ema_decay=None, grad_clip=None,
        device="cpu", out=out, seed=1,
    )  # fmt: skip
    try:
        train(model, mse, toy_data(), cfg)
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
        torch.set_num_threads(threads)


def sa_forwards(rank: int, world: int, gather: bool = True) -> dict[str, torch.Tensor]:
    """Two training forwards of the embedded recipe's real policy model on this rank's share of a fixed
    batch of 8; the SA targets (source/target side) of each. The second forward uses the queue."""
    import dataclasses

    from gevrm_cli.config import load_config
    from gevrm_cli.policies.gevrm.factory import build_policy_model
    from gevrm_cli.train.policy import PolicyTrainConfig

    sets = ["model.lowdim=[]", "model.goal_fusion=late", "model.sa_lambda=1.0"]  # the paper's SA design
    model_cfg = load_config(PolicyTrainConfig, "recipes/minicalvin/policy.yaml", sets, data="x.h5").model
    align = dataclasses.replace(
        model_cfg.alignment, queue_length=12, freeze_prototypes_steps=0, gather=gather
    )
    model_cfg = dataclasses.replace(model_cfg, alignment=align)
    torch.manual_seed(0)
    model = build_policy_model(model_cfg).train()
    g = torch.Generator().manual_seed(1)
    s = model_cfg.image_size
    obs, goal = torch.rand(8, 3, s, s, generator=g), torch.rand(8, 3, s, s, generator=g)
    actions = torch.rand(8, model_cfg.horizon, model_cfg.action_dim, generator=g) * 2 - 1
    b = 8 // world
    rows = slice(rank * b, (rank + 1) * b)
    out = {}
    for step in range(2):
        model(obs[rows], goal[rows], actions[rows])
        q_src, q_tgt = model.alignment.last_targets
        out[f"src{step}"], out[f"tgt{step}"] = q_src.contiguous(), q_tgt.contiguous()
    return out


def run_sa(rank: int, world: int, port: int, out: str, set_env: bool = True) -> None:
    """One rank of the 2-process SA test: init gloo, run :func:`sa_forwards`, save the targets."""
    import torch.distributed as dist
    from safetensors.torch import save_file

    if set_env:
        os.environ.update(torchrun_env(rank, world, port))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        save_file(sa_forwards(rank, world), os.path.join(out, f"rank{rank}.safetensors"))
    finally:
        dist.destroy_process_group()
        torch.set_num_threads(threads)
