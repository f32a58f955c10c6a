"""`gevrm collect`: writes CALVIN's on-disk layout, resumes, and round-trips through `ingest calvin`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.sim.collect import CollectConfig, collect_play, rollout_episode, to_relative_action
from gevrm_cli.task_table import TASK_NAMES

TINY = {"static_size": 32, "gripper_size": 16, "tasks_per_episode": 2}


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    out = tmp_path_factory.mktemp("play")
    cfg = CollectConfig(out=out, scenes=("D", "A"), episodes=1, seed=3, **TINY)
    return cfg, collect_play(cfg)


def test_calvin_layout(play):
    cfg, res = play
    root = cfg.out / "training"
    seg = np.load(root / "ep_start_end_ids.npy")
    lens = np.load(root / "ep_lens.npy")
    assert seg.shape == (2, 2) and seg[0, 0] == 0 and seg[1, 0] == seg[0, 1] + 1
    np.testing.assert_array_equal(lens, seg[:, 1] - seg[:, 0] + 1)
    files = sorted(p.name for p in root.glob("episode_*.npz"))
    assert files == [f"episode_{i:07d}.npz" for i in range(res.frames)]
    info = np.load(root / "scene_info.npy", allow_pickle=True).item()
    assert info == {"calvin_scene_D": [0, int(seg[0, 1])], "calvin_scene_A": [int(seg[1, 0]), int(seg[1, 1])]}
    z = np.load(root / "episode_0000005.npz")
    assert set(z.files) == {"rgb_static", "rgb_gripper", "actions", "rel_actions", "robot_obs", "scene_obs"}
    assert z["rgb_static"].shape == (32, 32, 3) and z["rgb_static"].dtype == np.uint8
    assert z["rgb_gripper"].shape == (16, 16, 3)
    for k, n in (("actions", 7), ("rel_actions", 7), ("robot_obs", 15), ("scene_obs", 24)):
        assert z[k].shape == (n,) and z[k].dtype == np.float64
    # CALVIN semantics: actions[t][:6] is the TCP pose at t+1; rel_actions from to_relative_action
    nxt = np.load(root / "episode_0000006.npz")
    np.testing.assert_allclose(z["actions"][:6], nxt["robot_obs"][:6], atol=1e-9)
    np.testing.assert_allclose(z["rel_actions"], to_relative_action(z["actions"], z["robot_obs"]))
    assert z["actions"][6] in (-1.0, 1.0) and np.all(np.abs(z["rel_actions"]) <= 1 + 1e-9)
    lang = np.load(root / "lang_annotations" / "auto_lang_ann.npy", allow_pickle=True).item()
    n = len(lang["language"]["ann"])
    assert n == res.windows >= 2 and len(lang["language"]["task"]) == len(lang["info"]["indx"]) == n
    assert lang["info"]["episodes"] == [] and set(lang["language"]["task"]) <= set(TASK_NAMES)
    for a, b in lang["info"]["indx"]:
        assert 0 <= a < b <= res.frames and any(s <= a and b - 1 <= e for s, e in seg)
    stats = yaml.safe_load((root / "statistics.yaml").read_text())
    assert len(stats["robot_obs"][0]["mean"]) == 15 and len(stats["scene_obs"][0]["std"]) == 24
    assert len(stats["act_min_bound"]) == len(stats["act_max_bound"]) == 7
    assert json.loads((root / "collect.json").read_text())["result"]["frames"] == res.frames
    assert not (cfg.out / ".staging").exists()


def test_ingest_round_trip(play, tmp_path):
    from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
    from gevrm_cli.data.reader import open_dataset

    cfg, res = play
    summary = ingest_calvin(cfg.out / "training", CalvinOptions(out=tmp_path / "play.h5"))
    assert summary.frames == res.frames and summary.episodes == 2 and summary.windows == res.windows
    ds = open_dataset(tmp_path / "play.h5")
    assert ds.n_frames == res.frames
    frames = ds.read_frames("rgb_static", 5, 6)
    np.testing.assert_array_equal(
        frames[0], np.load(cfg.out / "training" / "episode_0000005.npz")["rgb_static"]
    )


def test_resume_keeps_finished_episodes_and_refuses_overwrite(play, tmp_path):
    cfg, _ = play
    with pytest.raises(DatasetFormatError, match="exists"):
        collect_play(cfg)
    part = CollectConfig(out=tmp_path, scenes=("D",), episodes=2, seed=3, resume=True, **TINY)
    staged = rollout_episode(part, "D", 0)  # as if a run was interrupted after its first episode
    res = collect_play(part)
    assert res.resumed_episodes == 1 and res.episodes == 2
    assert (
        res.frames
        == staged["frames"] + np.diff(np.load(tmp_path / "training" / "ep_start_end_ids.npy")[1])[0] + 1
    )
    with pytest.raises(ConfigError):
        CollectConfig(out=tmp_path, scenes=("D", "D"))
    with pytest.raises(ConfigError):
        CollectConfig(out=tmp_path, scenes=("E",))


def test_cli_collect_json(tmp_path, capfd):
    from gevrm_cli.cli.app import run

    argv = ["collect", "--scenes", "B", "--episodes", "1", "--tasks-per-episode", "1", "--out", str(tmp_path)]
    assert run([*argv, "--static-size", "16", "--gripper-size", "8", "--hdf5", "--json"]) == 0
    d = json.loads(capfd.readouterr().out)  # fd-level: pybullet must not print on stdout
    assert d["episodes"] == 1 and d["frames"] > 0 and "calvin_scene_B" in d["scene_info"]
    assert (tmp_path / "training.h5").is_file() and d["hdf5"] == str(tmp_path / "training.h5")
    assert run([*argv, "--static-size", "16", "--gripper-size", "8"]) == 2  # exists, no --overwrite


def test_chains_mode_starts_every_episode_from_an_evaluation_start_state(tmp_path):
    from gevrm_cli.sim.scene import calvin_initial_states, state_for_initial_condition

    cfg = CollectConfig(out=tmp_path, scenes=("A",), episodes=2, seed=5, mode="chains", **TINY)
    starts = [state_for_initial_condition("A", c, None) for c in calvin_initial_states()]
    for k in range(2):
        summary = rollout_episode(cfg, "A", k)
        z = np.load(tmp_path / ".staging" / f"A_{k:05d}" / "frame_00000.npz")
        # the first recorded state is one of CALVIN's 192 start states, seeded as `gevrm eval` seeds it
        assert any(
            np.allclose(z["robot_obs"][:6], r[:6], atol=2e-3) and np.allclose(z["scene_obs"][6:9], s[6:9], atol=2e-3)
            and np.allclose(z["scene_obs"][:6], s[:6], atol=2e-3)
            for r, s in starts
        )  # fmt: skip
        assert summary["windows"] and summary["windows"][0]["start"] == 0
    with pytest.raises(ConfigError, match="mode"):
        CollectConfig(out=tmp_path, mode="random")


def test_oracle_goal_is_the_training_goal_frame(tmp_path):
    """goals=oracle with goal_select=final shows the frame a `goal: last` policy was trained on."""
    from gevrm_cli.evaluation.oracle_goals import OracleGoals
    from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig
    from gevrm_cli.sim import scene as sc
    from gevrm_cli.sim.collect import _env_for
    from gevrm_cli.sim.scene import calvin_initial_states, state_for_initial_condition

    cfg = CollectConfig(out=tmp_path, scenes=("A",), episodes=1, seed=2, mode="chains", **TINY)
    summary = rollout_episode(cfg, "A", 0)
    w = summary["windows"][0]
    goal = np.load(tmp_path / ".staging" / "A_00000" / f"frame_{w['end'] - 1:05d}.npz")["rgb_static"]
    rng = np.random.default_rng([cfg.seed, sc.SCENES.index("A"), 0])  # the start state collect drew
    states = calvin_initial_states()
    robot_obs, scene_obs = state_for_initial_condition("A", states[int(rng.integers(len(states)))], None)
    env = _env_for(cfg, "A")
    env.reset(robot_obs, scene_obs)
    oracle = OracleGoals(GevrmPolicyConfig(goals="oracle", goal_select="final"))
    oracle.bind(env, w["task"])
    # one recorded frame per frame of the training window, the last one the window's last frame
    assert len(oracle.frames) == w["end"] - w["start"]
    assert np.abs(oracle.frames[-1].astype(int) - goal.astype(int)).mean() < 0.5


def test_dart_noise_and_command_labels(tmp_path):
    from gevrm_cli.sim.collect import MAX_REL_POS, frame_actions

    robot = np.zeros(15)
    robot[3:6] = [3.1, 0.0, 0.0]
    command = np.array([0.5, -1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    actions, rel = frame_actions(robot, np.zeros(6), command, "command")
    assert np.allclose(actions[:3], [0.5 * MAX_REL_POS, -MAX_REL_POS, 0.0])
    assert actions[3] < 0  # 3.1 + 0.05 wraps past pi
    assert np.allclose(rel, [0.5, -1.0, 0.0, 1.0, 0.0, 0.0, 1.0], atol=1e-6)
    clean = rollout_episode(CollectConfig(out=tmp_path / "a", scenes=("A",), episodes=1, seed=4, mode="chains",
                                          **TINY), "A", 0)  # fmt: skip
    noisy_cfg = CollectConfig(out=tmp_path / "b", scenes=("A",), episodes=1, seed=4, mode="chains",
                              action_noise=0.3, **TINY)  # fmt: skip
    noisy = rollout_episode(noisy_cfg, "A", 0)
    za = np.load(tmp_path / "a" / ".staging" / "A_00000" / "frame_00005.npz")
    zb = np.load(tmp_path / "b" / ".staging" / "A_00000" / "frame_00005.npz")
    assert not np.allclose(za["robot_obs"][:3], zb["robot_obs"][:3], atol=1e-4)  # noise moved the arm
    z0a = np.load(tmp_path / "a" / ".staging" / "A_00000" / "frame_00000.npz")
    z0b = np.load(tmp_path / "b" / ".staging" / "A_00000" / "frame_00000.npz")
    np.testing.assert_array_equal(z0a["scene_obs"], z0b["scene_obs"])  # same start state ...
    assert clean["attempts"][0] == noisy["attempts"][0]  # ... and task: the noise has its own stream
    with pytest.raises(ConfigError, match="action_noise"):
        CollectConfig(out=tmp_path, action_noise=2.0)
    with pytest.raises(ConfigError, match="labels"):
        CollectConfig(out=tmp_path, labels="target")
