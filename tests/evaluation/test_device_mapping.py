"""Rank -> device and EGL device under a simulated ``torchrun`` (LOCAL_RANK, WORLD_SIZE, CUDA_VISIBLE_DEVICES
set, and torch told it has 4 GPUs): each rank and its eval workers run and render on their own GPU."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.evaluation.envs import egl_device, make_env
from gevrm_cli.policies.gevrm import factory
from gevrm_cli.utils import resolve_device

FAKE_ENV = "evaluation.evalfakes:make_env"


@pytest.fixture
def torchrun(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """Rank 6 of 8, local rank 2 on a node whose 4 visible GPUs are physical 4-7; EGL_VISIBLE_DEVICES unset."""
    for k, v in {
        "RANK": "6",
        "WORLD_SIZE": "8",
        "LOCAL_RANK": "2",
        "CUDA_VISIBLE_DEVICES": "4,5,6,7",
    }.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("EGL_VISIBLE_DEVICES", "")
    monkeypatch.delenv("EGL_VISIBLE_DEVICES")  # restored as it was after the test
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    return monkeypatch


def test_every_rank_resolves_to_its_local_gpu(torchrun: pytest.MonkeyPatch) -> None:
    assert resolve_device("auto") == resolve_device("cuda") == torch.device("cuda", 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1) and resolve_device("cpu").type == "cpu"
    assert factory._device("cuda") == torch.device("cuda", 2)  # load_policy_model / load_planner
    torchrun.setenv("LOCAL_RANK", "5")  # more eval ranks than GPUs share them; one visible GPU: cuda:0
    assert resolve_device("cuda") == torch.device("cuda", 1)
    torchrun.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda", 0)


def test_load_agent_config_puts_the_agent_on_the_ranks_gpu(
    tmp_path: Path, torchrun: pytest.MonkeyPatch
) -> None:
    yaml = tmp_path / "gevrm.yaml"
    yaml.write_text("checkpoint: policy/\ngoals: oracle\n")
    # what load_agent does with the eval device (the networks then go to cfg.device)
    cfg = factory.load_agent_config(str(yaml), str(resolve_device("cuda", field="device")))
    assert cfg.device == "cuda:2" and cfg.text_device == "auto"


def test_eval_defaults_to_cuda_for_learned_policies_and_keeps_cpu_elsewhere(
    tmp_path: Path, torchrun: pytest.MonkeyPatch
) -> None:
    learned = EvalConfig(policy="gevrm", checkpoint="x.yaml", chains=1, out=tmp_path)
    assert learned.device == "cuda"  # unindexed: every rank keys its records alike, each runs on its own GPU
    assert EvalConfig(policy="expert", chains=1, out=tmp_path).device == "cpu"
    assert EvalConfig(policy="gevrm", chains=1, device="cpu", out=tmp_path).device == "cpu"
    torchrun.setattr(torch.cuda, "is_available", lambda: False)
    assert EvalConfig(policy="gevrm", chains=1, out=tmp_path).device == "cpu"  # what the default was


def test_egl_renders_on_the_ranks_physical_gpu(tmp_path: Path, torchrun: pytest.MonkeyPatch) -> None:
    assert egl_device("cuda") == 6 and egl_device("cuda:0") == 4  # index 2 of CUDA_VISIBLE_DEVICES 4,5,6,7
    assert egl_device("cpu") == 6  # a CPU policy still renders on the rank's GPU (LOCAL_RANK mod 4)
    cfg = EvalConfig(
        policy="gevrm", checkpoint="x.yaml", env=FAKE_ENV, renderer="egl", chains=1, out=tmp_path
    )
    make_env(cfg).close()  # every Worker and lockstep slot builds its env here
    assert os.environ["EGL_VISIBLE_DEVICES"] == "6"
    torchrun.setenv("EGL_VISIBLE_DEVICES", "1")  # the user's choice wins
    make_env(cfg).close()
    assert os.environ["EGL_VISIBLE_DEVICES"] == "1"
    torchrun.delenv("CUDA_VISIBLE_DEVICES")
    assert egl_device("cuda") == 2
    torchrun.setattr(torch.cuda, "is_available", lambda: False)
    assert egl_device("cpu") is None
