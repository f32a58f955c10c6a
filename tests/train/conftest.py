"""A tiny gevrm HDF5 dataset (3 episodes of moving-block renders, one instruction each), built in code."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.testing.calvin import synthetic_frames
from gevrm_cli.utils import one_torch_thread

TASKS = [
    ("open_drawer", "open the drawer"),
    ("turn_on_lightbulb", "turn on the light"),
    ("push_red_block_left", "push the red block left"),
]


def make_tiny_h5(path: Path, size: int = 32, length: int = 30) -> Path:
    rng = np.random.default_rng(0)
    from gevrm_cli.data.ingest.calvin import ACTION_SPACE

    w = DatasetWriter(path, source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE)
    row = 0
    for e, (task, ann) in enumerate(TASKS):
        frames = synthetic_frames(length, size, size, rng, phase=2.0 * e)
        acts = rng.normal(0, 0.3, (length, 7)).astype(np.float32)
        w.add_episode({"rel_actions": acts}, {"rgb_static": frames}, source=f"ep{e}", scene="D")
        w.add_lang(episode=e, start=row, end=row + length, ann=ann, task=task)
        row += length
    return w.finalize()


def one_thread() -> contextlib.AbstractContextManager[None]:
    """Training fixtures run on one intra-op thread (the machine's 2 cores are shared)."""
    return one_torch_thread()


@pytest.fixture(scope="session")
def tiny_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_h5(tmp_path_factory.mktemp("data") / "tiny.h5")


@pytest.fixture(autouse=True)
def _few_threads() -> Iterator[None]:
    with one_thread():
        yield


RECIPE = "recipes/minicalvin/planner.yaml"
CLIPS = ["clips.frames=9", "clips.size=32", "clips.stride=2", "clips.frame_interval=1"]


def planner_cfg(data: Path, out: Path, vae: Path | None = None, **train):
    """The tiny planner recipe on the tiny dataset (9-frame 32x32 clips)."""
    from gevrm_cli.config import load_config
    from gevrm_cli.train.planner import PlannerTrainConfig

    t = {
        "steps": 60,
        "batch_size": 4,
        "lr": 2e-3,
        "warmup_steps": 5,
        "device": "cpu",
        "out": str(out),
        "log_every": 10,
    }
    t.update(train)
    sets = [*CLIPS, *(f"train.{k}={v}" for k, v in t.items())]
    return load_config(PlannerTrainConfig, RECIPE, sets, data=str(data), vae=str(vae) if vae else None)


@pytest.fixture(scope="session")
def tiny_vae(tiny_h5: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10-step VAE run (session-wide: the planner tests share it)."""
    from gevrm_cli.config import load_config
    from gevrm_cli.train.vae import VAETrainConfig, train_vae

    out = tmp_path_factory.mktemp("vae")
    sets = [
        "clips.frames=9",
        "clips.size=32",
        "clips.stride=3",
        "clips.frame_interval=1",
        "train.steps=10",
        "train.batch_size=2",
    ]
    sets += [f"train.out={out}", "train.device=cpu", "train.lr=3e-3"]
    with one_thread():
        train_vae(load_config(VAETrainConfig, "recipes/minicalvin/vae.yaml", sets, data=str(tiny_h5)))
    return out


@pytest.fixture(scope="session")
def tiny_planner(tiny_h5: Path, tiny_vae: Path, tmp_path_factory: pytest.TempPathFactory):
    """(run folder, TrainResult) of a 60-step tiny planner run."""
    from gevrm_cli.train.planner import train_planner

    out = tmp_path_factory.mktemp("planner")
    with one_thread():
        return out, train_planner(planner_cfg(tiny_h5, out, tiny_vae))
