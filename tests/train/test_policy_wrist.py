"""The wrist camera as a second policy input (``model.wrist_camera``): training reads it, the closed
loop feeds it, and a policy that needs it learns what a static-camera policy cannot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.config import load_config
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError, GevrmError, MissingObservationError
from gevrm_cli.instructions import VAL_INSTRUCTIONS
from gevrm_cli.policies.gevrm.agent import GevrmPolicy
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import load_policy_model
from gevrm_cli.train.policy import PolicyDataConfig, PolicyDataset, PolicyTrainConfig, train_policy
from tests.train.conftest import one_thread

RECIPES = Path(__file__).resolve().parents[2] / "recipes" / "minicalvin"
TASKS = ("open_drawer", "turn_on_led", "push_red_block_left")
ACTIONS = {t: np.array([0.8 * (i - 1), 0.5, -0.5 * i, 0, 0, 0, 1 - 2 * (i % 2)]) for i, t in enumerate(TASKS)}
WRIST_COLOURS = ((220, 30, 30), (30, 220, 30), (30, 30, 220))
LENGTH = 16


def _static_frames(rng: np.random.Generator) -> np.ndarray:
    """One fixed random scene repeated: the static camera (and so the goal) tells the episodes apart
    in nothing."""
    return np.repeat(rng.integers(0, 255, (1, 16, 16, 3), dtype=np.uint8), LENGTH, axis=0)


def make_wrist_h5(path: Path, wrist: bool = True) -> Path:
    """Three episodes whose constant action is told only by the colour of their wrist-camera frames
    (24 px, so the policy's 16 px input is a resize)."""
    from gevrm_cli.data.ingest.calvin import ACTION_SPACE

    rng = np.random.default_rng(0)
    static = _static_frames(rng)
    w = DatasetWriter(path, source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE)
    for e, task in enumerate(TASKS):
        cams = {"rgb_static": static}
        if wrist:
            noise = rng.integers(-20, 20, (LENGTH, 24, 24, 3))
            cams["rgb_gripper"] = np.clip(np.array(WRIST_COLOURS[e]) + noise, 0, 255).astype(np.uint8)
        acts = np.tile(ACTIONS[task], (LENGTH, 1)).astype(np.float32)
        robot = np.zeros((LENGTH, 15), np.float32)
        w.add_episode({"rel_actions": acts, "robot_obs": robot}, cams, source=f"ep{e}", scene="A")
        w.add_lang(episode=e, start=e * LENGTH, end=(e + 1) * LENGTH, ann=VAL_INSTRUCTIONS[task], task=task)
    return w.finalize()


class StaticGoals:
    """Goals that are the current static frame (the fixed scene of these files)."""

    kind, stride = "oracle", 1

    def reset(self) -> None:
        pass

    def bind(self, env: object, task: str) -> None:
        pass

    def fork(self) -> StaticGoals:
        return self

    def plan(self, history, instruction, generator) -> torch.Tensor:
        return torch.from_numpy(np.stack([history[-1]] * 2))


@pytest.fixture(scope="module")
def wrist_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_wrist_h5(tmp_path_factory.mktemp("wrist") / "wrist.h5")


def _train(data: Path, out: Path, wrist: bool) -> object:
    cfg = load_config(
        PolicyTrainConfig,
        RECIPES / "policy.yaml",
        data=str(data),
        overrides=[
            "model.kind=mlp",
            *(["model.wrist_camera=true", "model.wrist_size=16"] if wrist else []),
            "model.image_size=16",
            "model.encoder.base_width=8",
            "model.encoder.depths=[1]",
            "model.score.hidden_dim=64",
            "model.score.num_blocks=1",
            "model.lowdim=[]",
            "dataset.augment.enabled=false",
            "train.steps=250",
            "train.lr=3e-3",
            "train.schedule=constant",
            "train.batch_size=16",
            "train.log_every=10",
            "train.ckpt_every=250",
            "train.warmup_steps=1",
            "train.ema_decay=null",
            f"train.out={out}",
        ],
    )
    with one_thread():
        return train_policy(cfg)


def test_samples_carry_the_wrist_frame_at_its_own_size_and_no_wrist_goal(wrist_h5: Path) -> None:
    ds = PolicyDataset(wrist_h5, PolicyDataConfig(lang_only=True), 4, 16, wrist_size=8)
    s = ds[LENGTH + 3]  # the second episode: the green wrist frames
    assert s["obs"].shape == (3, 16, 16) and s["goal"].shape == (3, 16, 16)
    assert s["wrist"].shape == (3, 8, 8) and s["wrist"].dtype == torch.uint8
    mean = s["wrist"].float().mean(dim=(1, 2))
    assert mean[1] > 150 and mean[0] < 80 and mean[2] < 80, mean
    assert "goal.rgb_gripper" not in ds.windows[0]  # only the static camera is a goal
    assert "wrist" not in PolicyDataset(wrist_h5, PolicyDataConfig(lang_only=True), 4, 16)[0]


def test_a_policy_reads_the_wrist_camera_where_the_static_one_says_nothing(
    wrist_h5: Path, tmp_path: Path
) -> None:
    blind = _train(wrist_h5, tmp_path / "static", wrist=False)
    res = _train(wrist_h5, tmp_path / "wrist", wrist=True)
    # the static-only policy can do no better than the mean action; the wrist policy fits each one
    assert blind.final_loss > 0.3 * blind.first_loss, (blind.first_loss, blind.final_loss)
    assert res.final_loss < blind.final_loss / 10, (res.final_loss, blind.final_loss)
    model = load_policy_model(res.checkpoint)
    assert model.config.wrist_camera and model.wrist_encoder is not None
    agent = GevrmPolicy(model, GevrmPolicyConfig(goals="oracle", temperature=0.0), StaticGoals())
    static = _static_frames(np.random.default_rng(0))[0]
    obs, instructions = [], []
    for e, task in enumerate(TASKS):
        wrist = np.full((32, 32, 3), WRIST_COLOURS[e], np.uint8)  # the closed loop renders its own size
        obs.append({"rgb_obs": {"rgb_static": static, "rgb_gripper": wrist}, "robot_obs": np.zeros(15)})
        instructions.append(VAL_INSTRUCTIONS[task])
        agent.reset()
        a = agent.step(obs[-1], instructions[-1])
        np.testing.assert_allclose(a[:3], ACTIONS[task][:3], atol=0.2)
        assert a[6] == ACTIONS[task][6]
    # lockstep: three closed loops in one batched forward, each with its own wrist frame
    members = [agent.fork() for _ in TASKS]
    for m in members:
        m.reset()
    batched = GevrmPolicy.step_batch(members, obs, instructions)
    np.testing.assert_allclose(batched[:, :3], np.stack([ACTIONS[t][:3] for t in TASKS]), atol=0.2)
    assert agent.describe()["wrist_camera"] is True
    # an env that renders no wrist camera: one error that stops the evaluation (a GevrmError), not a
    # failed chain per chain
    with pytest.raises(MissingObservationError, match="rgb_gripper.*--gripper-size") as e:
        agent.step({"rgb_obs": {"rgb_static": static}, "robot_obs": np.zeros(15)}, VAL_INSTRUCTIONS[TASKS[0]])
    assert isinstance(e.value, GevrmError)


def test_a_file_without_the_wrist_camera_is_refused_by_name(tmp_path: Path) -> None:
    data = make_wrist_h5(tmp_path / "static_only.h5", wrist=False)
    with pytest.raises(DatasetFormatError, match=r"static_only\.h5.*rgb_gripper"):
        PolicyDataset(data, PolicyDataConfig(lang_only=True), 4, 16, wrist_size=16)


def test_wrist_settings_that_cannot_work_are_refused(wrist_h5: Path, tmp_path: Path) -> None:
    from gevrm_cli.errors import ConfigError

    for setting in ("model.wrist_size=32", "dataset.wrist_camera=rgb_static"):  # without wrist_camera
        cfg = load_config(PolicyTrainConfig, RECIPES / "policy.yaml", [setting, f"train.out={tmp_path}"],
                          data=str(wrist_h5))  # fmt: skip
        with pytest.raises(ConfigError, match="needs model.wrist_camera=true"):
            train_policy(cfg)
    assert not (tmp_path / "checkpoints").exists()
    with pytest.raises(ValueError, match="state baselines read no images"):
        PolicyModelConfig(kind="state", lowdim=["robot_obs"], wrist_camera=True)
    with pytest.raises(ValueError, match="wrist_size=4"):
        PolicyModelConfig(wrist_camera=True, wrist_size=4)
