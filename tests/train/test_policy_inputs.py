"""Policy inputs beyond the static image: lowdim vectors, the privileged-state baseline, and that the
closed loop builds exactly the vectors training saw."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.config import load_config
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.instructions import (
    TRAIN_INSTRUCTIONS,
    VAL_INSTRUCTIONS,
    instruction_one_hot,
    task_for_instruction,
    task_one_hot,
)
from gevrm_cli.policies.gevrm.agent import GevrmPolicy
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model, load_policy_model
from gevrm_cli.policies.gevrm.networks import robot_delta, robot_features, scene_features
from gevrm_cli.task_table import TASK_NAMES
from gevrm_cli.train.policy import PolicyDataConfig, PolicyDataset, PolicyTrainConfig, train_policy
from tests.train.conftest import one_thread

RECIPES = Path(__file__).resolve().parents[2] / "recipes" / "minicalvin"
TASKS = ("open_drawer", "turn_on_led", "push_red_block_left")
# each task has its own constant action, so a policy that reads the task input can fit it exactly
TASK_ACTION = {
    t: np.array([0.8 * (i - 1), 0.5, -0.5 * i, 0, 0, 0, 1 - 2 * (i % 2)]) for i, t in enumerate(TASKS)
}


def make_state_h5(path: Path, length: int = 24) -> Path:
    rng = np.random.default_rng(0)
    from gevrm_cli.data.ingest.calvin import ACTION_SPACE

    w = DatasetWriter(path, source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE)
    row = 0
    for e, task in enumerate(TASKS):
        robot = rng.normal(0, 0.2, (length, 15)).astype(np.float32)
        scene = rng.normal(0, 0.2, (length, 24)).astype(np.float32)
        acts = np.tile(TASK_ACTION[task], (length, 1)).astype(np.float32)
        frames = rng.integers(0, 255, (length, 16, 16, 3), dtype=np.uint8)
        w.add_episode(
            {"rel_actions": acts, "robot_obs": robot, "scene_obs": scene},
            {"rgb_static": frames},
            source=f"ep{e}",
            scene="A",
        )
        w.add_lang(episode=e, start=row, end=row + length, ann=VAL_INSTRUCTIONS[task], task=task)
        row += length
    return w.finalize()


@pytest.fixture(scope="module")
def state_h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_state_h5(tmp_path_factory.mktemp("state") / "state.h5")


def test_every_instruction_names_exactly_one_task() -> None:
    for task in TASK_NAMES:
        assert task_for_instruction(VAL_INSTRUCTIONS[task]) == task
        for phrase in TRAIN_INSTRUCTIONS[task]:
            assert task_for_instruction(phrase.upper() + " ") == task
    assert task_for_instruction("dance a little") is None


def test_lowdim_vectors_follow_the_documented_layout(state_h5: Path) -> None:
    keys = ["robot_obs", "robot_delta", "scene_obs", "task"]
    ds = PolicyDataset(state_h5, PolicyDataConfig(lang_only=True), 4, 16, lowdim=keys, images=False)
    from gevrm_cli.data.reader import GevrmFile

    with GevrmFile(state_h5) as f:
        robot, scene = f.read("robot_obs"), f.read("scene_obs")
    v0 = ds.lowdim_vector(0, 0, "open_drawer")  # first frame of an episode: no previous move
    assert v0.shape == (18 + 7 + 33 + 34,)
    np.testing.assert_allclose(v0[:18], robot_features(robot[0]), atol=1e-6)
    np.testing.assert_allclose(v0[:3], robot[0, :3], atol=1e-6)
    np.testing.assert_allclose(v0[3:9], np.r_[np.sin(robot[0, 3:6]), np.cos(robot[0, 3:6])], atol=1e-6)
    np.testing.assert_allclose(v0[9:18], robot[0, 6:], atol=1e-6)
    np.testing.assert_array_equal(v0[18:25], 0)
    np.testing.assert_allclose(v0[25:58], scene_features(scene[0]), atol=1e-6)
    np.testing.assert_allclose(v0[25:34], scene[0, :9], atol=1e-6)
    assert v0[58 + TASK_NAMES.index("open_drawer")] == 1 and v0[58:].sum() == 1
    v5 = ds.lowdim_vector(5, 0, "open_drawer")
    np.testing.assert_allclose(v5[18:25], robot_delta(robot[5], robot[4]), atol=1e-6)
    v24 = ds.lowdim_vector(24, 1, "turn_on_led")  # second episode starts at row 24: delta resets
    np.testing.assert_array_equal(v24[18:25], 0)
    item = ds[0]
    assert item["obs"].numel() == 0 and item["lowdim"].shape == (92,)
    mean, std = ds.lowdim_stats()
    assert len(mean) == len(std) == 92 and all(s > 0 for s in std) and mean[58:] == [0.0] * 34


def test_block_offsets_are_each_block_minus_the_tcp(state_h5: Path) -> None:
    ds = PolicyDataset(
        state_h5, PolicyDataConfig(lang_only=True), 4, 16, lowdim=["block_offsets"], images=False
    )
    from gevrm_cli.data.reader import GevrmFile

    with GevrmFile(state_h5) as f:
        robot, scene = f.read("robot_obs"), f.read("scene_obs")
    v = ds.lowdim_vector(3, 0, "open_drawer")
    want = np.r_[scene[3, 6:9] - robot[3, :3], scene[3, 12:15] - robot[3, :3], scene[3, 18:21] - robot[3, :3]]
    np.testing.assert_allclose(v, want, atol=1e-6)
    mean, std = ds.lowdim_stats()
    assert len(mean) == 9 and all(s > 0 for s in std)


def test_target_offset_is_the_named_block_seen_from_the_tcp(state_h5: Path) -> None:
    ds = PolicyDataset(
        state_h5, PolicyDataConfig(lang_only=True), 4, 16, lowdim=["target_offset"], images=False
    )
    from gevrm_cli.data.reader import GevrmFile

    with GevrmFile(state_h5) as f:
        robot, scene = f.read("robot_obs").astype(np.float64), f.read("scene_obs").astype(np.float64)
    v = ds.lowdim_vector(3, 0, "push_red_block_left")  # red: scene_obs 6:9
    np.testing.assert_allclose(v, np.r_[scene[3, 6:9] - robot[3, :3], 1], atol=1e-5)
    v = ds.lowdim_vector(3, 0, "lift_pink_block_table")  # pink: 18:21
    np.testing.assert_allclose(v[:3], scene[3, 18:21] - robot[3, :3], atol=1e-6)
    assert ds.lowdim_vector(3, 0, "open_drawer").tolist() == [0.0] * 4  # names no block
    mean, std = ds.lowdim_stats()
    assert mean == [0.0] * 4 and std == [0.05] * 3 + [1.0]


def test_euler_angles_are_continuous_across_plus_minus_pi() -> None:
    a, b = np.zeros(15), np.zeros(15)
    a[3], b[3] = np.pi - 0.005, -np.pi + 0.005  # one pose, two raw values 2π apart
    assert np.abs(robot_features(a) - robot_features(b)).max() < 0.02
    s1, s2 = np.zeros(24), np.zeros(24)
    s1[11], s2[11] = np.pi - 0.005, -np.pi + 0.005  # the red block's yaw
    assert np.abs(scene_features(s1) - scene_features(s2)).max() < 0.02


def test_robot_delta_restarts_at_each_subtask_in_training_and_closed_loop(tmp_path: Path) -> None:
    """Two subtasks in one episode: training zeroes the delta at the second window's first frame, as
    the closed loop does after the reset at every subtask; the two build the same vectors."""
    from gevrm_cli.data.ingest.calvin import ACTION_SPACE

    rng = np.random.default_rng(1)
    n = 20
    robot = rng.normal(0, 0.2, (n, 15)).astype(np.float32)
    robot[:, 3] = np.where(np.arange(n) % 2 == 0, 3.1, -3.1)  # roll flips sign every frame
    scene = rng.normal(0, 0.2, (n, 24)).astype(np.float32)
    w = DatasetWriter(
        tmp_path / "two.h5", source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE
    )
    w.add_episode(
        {"rel_actions": np.zeros((n, 7), np.float32), "robot_obs": robot, "scene_obs": scene},
        {"rgb_static": np.zeros((n, 16, 16, 3), np.uint8)},
        source="ep0",
        scene="A",
    )
    w.add_lang(episode=0, start=0, end=8, ann=VAL_INSTRUCTIONS["open_drawer"], task="open_drawer")
    w.add_lang(episode=0, start=8, end=n, ann=VAL_INSTRUCTIONS["turn_on_led"], task="turn_on_led")
    path = w.finalize()
    keys = ["robot_obs", "robot_delta", "scene_obs", "task"]
    ds = PolicyDataset(path, PolicyDataConfig(lang_only=True), 1, 16, lowdim=keys, images=False)
    rows = {int(ds.windows.rows[i]): i for i in range(len(ds))}
    train_vecs = {r: ds[i]["lowdim"].numpy() for r, i in rows.items()}
    np.testing.assert_array_equal(train_vecs[8][18:25], 0)  # first frame of the second subtask
    assert abs(train_vecs[9][21]) < 0.1  # the roll flip is a small move (0.08 rad), not 2π
    cfg = PolicyModelConfig(kind="state", lowdim=keys, action_dim=7, horizon=1)
    policy = GevrmPolicy(
        build_policy_model(cfg), GevrmPolicyConfig(goals="oracle"), task_vector=instruction_one_hot
    )
    for start, end, task in ((0, 8, "open_drawer"), (8, n, "turn_on_led")):
        policy.reset()  # the evaluator resets the policy at every subtask
        for r in range(start, end):
            loop = policy._lowdim({"robot_obs": robot[r], "scene_obs": scene[r]}, VAL_INSTRUCTIONS[task])
            np.testing.assert_allclose(loop[0].numpy(), train_vecs[r], atol=1e-6, err_msg=f"row {r}")


def test_robot_delta_wraps_euler_angles() -> None:
    a, b = np.zeros(15), np.zeros(15)
    a[3], b[3] = np.pi - 0.01, -np.pi + 0.01
    assert robot_delta(a, b)[3] == pytest.approx(-0.02, abs=1e-6)
    assert task_one_hot("not a task").sum() == 0


def test_bad_lowdim_settings_are_refused(state_h5: Path) -> None:
    with pytest.raises(ValueError, match="lowdim"):
        PolicyModelConfig(kind="state")
    with pytest.raises(ValueError, match="wrist"):
        PolicyModelConfig(lowdim=["wrist"])
    with pytest.raises(ValueError, match="twice"):
        PolicyModelConfig(lowdim=["task", "task"])
    from gevrm_cli.errors import ConfigError

    for key in ("task", "target_offset"):  # both read the language window's task
        with pytest.raises(ConfigError, match="lang_only"):
            PolicyDataset(state_h5, PolicyDataConfig(lang_only=False), 4, 16, lowdim=[key])


def test_settings_that_would_change_nothing_are_refused(state_h5: Path, tmp_path: Path) -> None:
    from gevrm_cli.errors import ConfigError

    def cfg(*sets: str) -> PolicyTrainConfig:
        recipe = RECIPES / "policy_state.yaml"
        return load_config(PolicyTrainConfig, recipe, [*sets, f"train.out={tmp_path}"], data=str(state_h5))

    with pytest.raises(ConfigError, match="sees no goal images"):
        train_policy(cfg("dataset.goal_recon.vae=runs/vae"))
    with pytest.raises(ConfigError, match="augment.enabled=true"):
        train_policy(cfg("dataset.augment.lowdim_noise=0.1"))  # the state recipe's augment is off
    assert not (tmp_path / "checkpoints").exists()


def test_state_baseline_learns_the_task_to_action_map_and_runs_closed_loop(
    state_h5: Path, tmp_path: Path
) -> None:
    cfg = load_config(
        PolicyTrainConfig,
        RECIPES / "policy_state.yaml",
        data=str(state_h5),
        overrides=[
            "model.score.hidden_dim=64",
            "model.score.num_blocks=1",
            "train.steps=300",
            "train.lr=3e-3",
            "train.schedule=constant",
            "train.batch_size=16",
            "train.log_every=10",
            "train.ckpt_every=150",
            "train.warmup_steps=1",
            "train.ema_decay=null",
            f"train.out={tmp_path / 'state'}",
        ],
        val_data=str(state_h5),
    )
    with one_thread():
        res = train_policy(cfg)
    assert res.final_loss < res.first_loss / 20, (res.first_loss, res.final_loss)
    # --val-data: a held-out error row at each checkpoint, far below predicting the mean action
    import json

    rows = [json.loads(x) for x in (tmp_path / "state" / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val_arm_mae" in r]
    assert [r["step"] for r in val] == [150, 300]
    assert val[-1]["val_arm_mae"] < 0.2 * val[-1]["val_arm_mae_mean_action"], val[-1]
    assert val[-1]["val_gripper_acc"] == 1.0 and val[-1]["val_samples"] == 3 * 24
    model = load_policy_model(res.checkpoint)
    assert model.encoder is None and model.alignment is None  # no images at all
    agent = GevrmPolicy(
        model, GevrmPolicyConfig(goals="oracle", temperature=0.0), task_vector=instruction_one_hot
    )
    from gevrm_cli.data.reader import GevrmFile

    with GevrmFile(state_h5) as f:
        robot, scene = f.read("robot_obs"), f.read("scene_obs")
    for e, task in enumerate(TASKS):  # each episode's first frame (no previous move, as after reset)
        agent.reset()
        obs = {"robot_obs": robot[24 * e], "scene_obs": scene[24 * e], "rgb_obs": {
            "rgb_static": np.zeros((16, 16, 3), np.uint8)}}  # fmt: skip
        a = agent.step(obs, VAL_INSTRUCTIONS[task])
        np.testing.assert_allclose(a[:6], TASK_ACTION[task][:6], atol=0.15)
        assert a[6] == TASK_ACTION[task][6]
    # a policy without goal images refuses a VAE for them (it would change nothing)
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.policies.gevrm.factory import load_agent

    with pytest.raises(ConfigError, match="sees no goals"):
        load_agent(str(res.checkpoint), overrides={"goals": "oracle", "oracle_vae": str(tmp_path / "vae")})


@pytest.mark.parametrize(
    "keys",
    [
        ["robot_obs", "robot_delta", "scene_obs", "task"],
        ["robot_obs", "block_offsets", "task"],
        ["robot_obs", "target_offset"],
    ],
)
def test_the_agent_builds_the_lowdim_vector_training_saw(state_h5: Path, keys: list[str]) -> None:
    ds = PolicyDataset(state_h5, PolicyDataConfig(lang_only=True), 4, 16, lowdim=keys, images=False)
    from gevrm_cli.data.reader import GevrmFile

    with GevrmFile(state_h5) as f:
        robot, scene = f.read("robot_obs"), f.read("scene_obs")
    cfg = PolicyModelConfig(kind="state", lowdim=keys, score=ScoreNetConfig(hidden_dim=8, num_blocks=1))
    agent = GevrmPolicy(
        build_policy_model(cfg), GevrmPolicyConfig(goals="oracle"), task_vector=instruction_one_hot
    )
    agent.reset()
    for row in range(24, 30):  # the second episode, from its first frame, as a closed loop sees it
        obs = {"robot_obs": robot[row].astype(np.float64), "scene_obs": scene[row].astype(np.float64)}
        got = agent._lowdim(obs, VAL_INSTRUCTIONS["push_red_block_left"])
        want = ds.lowdim_vector(row, 1, "push_red_block_left")
        np.testing.assert_allclose(got[0].numpy(), want, atol=1e-5)
    assert isinstance(got, torch.Tensor)


def test_val_samples_below_one_is_refused(state_h5: Path, tmp_path: Path) -> None:
    from gevrm_cli.errors import ConfigError

    cfg = load_config(
        PolicyTrainConfig,
        RECIPES / "policy_state.yaml",
        data=str(state_h5),
        val_data=str(state_h5),
        overrides=["val_samples=0", f"train.out={tmp_path / 'x'}"],
    )
    with pytest.raises(ConfigError, match="val_samples"):
        train_policy(cfg)
    assert not (tmp_path / "x").exists()  # refused before anything is written
