"""Worker for the 2-process gloo FSDP tests: a tiny STDiT planner trained on random latents (kept
importable, spawned by torch.multiprocessing)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from ._ddp_worker import torchrun_env

TEXTS = ["open the drawer", "turn on the light", "push the red block left", "lift the blue block"]
STEPS = 4

# (run folder, sharding of the first half, sharding of the resumed half); None = one run of STEPS
RUNS: list[tuple[str, str, str | None]] = [
    ("ddp", "ddp", None),  # the reference
    ("fsdp", "fsdp", "fsdp"),  # FSDP: save at step 2, resume to 4
    ("ddp_to_fsdp", "ddp", "fsdp"),
    ("fsdp_to_ddp", "fsdp", "ddp"),
]


class Latents(torch.utils.data.Dataset):
    """8 random latent clips (4 channels, 3 latent frames, 4 x 4) with instructions."""

    def __init__(self) -> None:
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(8, 4, 3, 4, 4, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {"latents": self.x[i], "text": TEXTS[i % len(TEXTS)]}


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "latents": torch.stack([it["latents"] for it in items]),
        "text": [it["text"] for it in items],
        "fps": torch.tensor(30.0),
    }


def train_once(out: Path, sharding: str, steps: int, resume: bool) -> None:
    from gevrm_cli.models.planner import PlannerConfig
    from gevrm_cli.train.config import TrainConfig
    from gevrm_cli.train.planner import TrainablePlanner, _loss
    from gevrm_cli.train.trainer import train

    torch.manual_seed(0)  # the same initial weights on every rank and in every run
    planner = TrainablePlanner(PlannerConfig.tiny())
    planner.vae.requires_grad_(False).eval()
    cfg = TrainConfig(
        steps=STEPS, stop_after=steps, batch_size=2, lr=1e-3, eps=1e-8, warmup_steps=0, ema_decay=0.9,
        grad_clip=1.0, device="cpu", out=str(out), seed=1, sharding=sharding, resume=resume, ckpt_every=2,
    )  # fmt: skip
    train(planner, _loss, Latents(), cfg, collate_fn=collate)


def run(rank: int, world: int, port: int, root: str, set_env: bool = True) -> None:
    """Every run of :data:`RUNS` on this rank, in one gloo process group."""
    import torch.distributed as dist

    if set_env:  # in a spawned child; the test process sets them with monkeypatch instead
        os.environ.update(torchrun_env(rank, world, port))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        for name, first, then in RUNS:
            out = Path(root) / name
            train_once(out, first, STEPS if then is None else 2, resume=False)
            if then is not None:
                train_once(out, then, STEPS, resume=True)
    finally:
        dist.destroy_process_group()
        torch.set_num_threads(threads)
