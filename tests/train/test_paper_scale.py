"""The paper-scale recipes as an 8-GPU lab would run them: the planner trains with activation
checkpointing and T5 settings that name where T5 lives, and the policy's global batch is the paper's 256
whatever the number of processes (train.batch_size is per process)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gevrm_cli.cli.train import _load, _say_batch
from gevrm_cli.config import load_config
from gevrm_cli.errors import ConfigError
from gevrm_cli.train.config import TrainConfig
from gevrm_cli.train.planner import PlannerTrainConfig
from gevrm_cli.train.policy import PolicyTrainConfig
from gevrm_cli.train.trainer import train

from ._ddp_worker import mse, toy_data

PAPER = Path("recipes/calvin_abc_d")


def test_the_paper_planner_recipe_checkpoints_activations_and_places_t5() -> None:
    cfg = load_config(PlannerTrainConfig, PAPER / "planner.yaml", data="calvin_abc.h5")
    stdit, text = cfg.planner.stdit, cfg.planner.text
    assert stdit.grad_checkpoint and stdit.depth == 28 and stdit.hidden_size == 1152  # XL/2, as Open-Sora
    assert (text.kind, text.t5_dim, text.device, text.dtype) == ("t5", 4096, "auto", "auto")
    assert cfg.train.batch_size == 6 and cfg.train.global_batch_size is None  # per GPU, as Open-Sora's bs


def test_global_batch_size_is_split_over_processes_or_refused_in_one_line() -> None:
    cfg = TrainConfig(global_batch_size=256)
    assert cfg.per_process(1).batch_size == 256 and cfg.per_process(8).batch_size == 32
    assert TrainConfig(global_batch_size=256, grad_accum=2).per_process(8).batch_size == 16
    assert TrainConfig(batch_size=6).per_process(8).batch_size == 6  # unset: batch_size as given, per process
    with pytest.raises(ConfigError, match="train.global_batch_size=256: is not divisible by 3 processes"):
        cfg.per_process(3)
    assert (
        cfg.batch_line(8)
        == "batch: 32 per process x 8 process(es) x grad_accum 1 = 256 samples per optimizer step"
    )


def test_the_documented_8_gpu_policy_command_gives_the_papers_256(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    def load() -> PolicyTrainConfig:  # what `gevrm train policy calvin_abc.h5 --recipe ... --out tmp` loads
        return _load(PolicyTrainConfig, "policy", PAPER / "policy.yaml", None, {"out": str(tmp_path)},
                     data=Path("calvin_abc.h5"))  # fmt: skip

    monkeypatch.setenv("WORLD_SIZE", "8")  # torchrun --nproc_per_node 8, as the recipe's header says
    monkeypatch.setenv("RANK", "0")
    cfg = load()
    assert cfg.train.per_process(8).batch_size == 32
    _say_batch(cfg.train)
    assert "32 per process x 8 process(es) x grad_accum 1 = 256 samples" in capsys.readouterr().err
    monkeypatch.setenv("WORLD_SIZE", "6")
    with pytest.raises(ConfigError, match="not divisible by 6 processes"):
        load()


def test_the_trainer_steps_on_the_derived_batch_and_records_it(tmp_path: Path) -> None:
    torch.manual_seed(0)
    seen: list[int] = []

    def loss(model: torch.nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        seen.append(len(batch[0]))
        return mse(model, batch)

    cfg = TrainConfig(
        steps=2, batch_size=3, global_batch_size=8, ema_decay=None, device="cpu", out=str(tmp_path)
    )
    train(torch.nn.Linear(3, 1), loss, toy_data(32), cfg)
    assert seen == [8, 8]
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["batch"].startswith("batch: 8 per process x 1 process(es)") and run["train"]["batch_size"] == 8
