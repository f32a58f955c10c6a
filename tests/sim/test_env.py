"""TabletopEnv: CALVIN observation/state layouts, action scaling and formats, scene logic, scenes A-D."""

from __future__ import annotations

import numpy as np
import pytest

from gevrm_cli.sim import scene as sc
from gevrm_cli.sim.env import TabletopEnv

# calvin.md §2.2/§2.4, entry 0 of get_sequences(1000)
COND0 = {
    "led": 1, "lightbulb": 1, "slider": "left", "drawer": "open",
    "red_block": "slider_left", "blue_block": "table", "pink_block": "slider_right", "grasped": 0,
}  # fmt: skip
HOLD = np.array([0, 0, 0, 0, 0, 0, 1.0])


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv("D", static_size=0, gripper_size=0)
    yield e
    e.close()


def test_fnv1_and_initial_condition_match_calvin_vectors():
    # pyhash's own vectors (calvin.md §2.4)
    assert sc.fnv1_32("test") == 3910690890
    assert sc.fnv1_32(str(COND0.values())) == 2138410836
    robot_obs, scene_obs = sc.state_for_initial_condition("D", COND0)
    np.testing.assert_allclose(scene_obs[[11, 17, 23]], [1.885941, 1.488143, 1.468399], atol=1e-6)
    np.testing.assert_allclose(scene_obs[12:14], [0.23, -0.12], atol=1e-3)  # blue took the swapped slot
    assert scene_obs[0] == pytest.approx(0.28) and scene_obs[1] == pytest.approx(0.22)
    assert scene_obs[3] == pytest.approx(0.088) and scene_obs[4] == 1 and scene_obs[5] == 1
    np.testing.assert_array_equal(robot_obs, sc.DEFAULT_ROBOT_OBS)


def test_reset_reproduces_calvin_state_layout(env):
    robot_obs, scene_obs = sc.state_for_initial_condition("D", COND0)
    obs = env.reset(robot_obs, scene_obs)
    assert obs["robot_obs"].shape == (15,) and obs["robot_obs"].dtype == np.float64
    assert obs["scene_obs"].shape == (24,) and obs["scene_obs"].dtype == np.float64
    # same Panda kinematics as CALVIN: the fixed joints give CALVIN's TCP pose (calvin.md §2.4)
    np.testing.assert_allclose(obs["robot_obs"][:7], robot_obs[:7], atol=2e-4)
    np.testing.assert_allclose(obs["robot_obs"][7:14], robot_obs[7:14], atol=1e-4)
    assert obs["robot_obs"][14] == 1.0
    np.testing.assert_allclose(obs["scene_obs"][:6], scene_obs[:6], atol=2e-3)
    np.testing.assert_allclose(obs["scene_obs"][6:9], scene_obs[6:9], atol=2e-3)  # red block position
    info = env.get_info()
    assert set(info) == {"robot_info", "scene_info"}
    si = info["scene_info"]
    assert set(si) == {"fixed_objects", "movable_objects", "doors", "buttons", "switches", "lights"}
    links = si["fixed_objects"]["table"]["links"]
    assert {"base_link", "drawer_link", "plank_link", "slide_link", "button_link", "switch_link"} <= set(
        links
    )
    blue = si["movable_objects"]["block_blue"]
    assert (si["fixed_objects"]["table"]["uid"], -1) in {(c[2], c[4]) for c in blue["contacts"]}
    red = si["movable_objects"]["block_red"]
    assert (si["fixed_objects"]["table"]["uid"], links["plank_link"]) in {
        (c[2], c[4]) for c in red["contacts"]
    }
    assert si["lights"]["led"]["logical_state"] == 1


def test_rgb_observations_and_sizes():
    with TabletopEnv("D", static_size=64, gripper_size=32) as e:
        obs = e.reset()
        assert (
            obs["rgb_obs"]["rgb_static"].shape == (64, 64, 3)
            and obs["rgb_obs"]["rgb_static"].dtype == np.uint8
        )
        assert obs["rgb_obs"]["rgb_gripper"].shape == (32, 32, 3)
        assert obs["rgb_obs"]["rgb_static"].std() > 5  # not a blank frame
    with TabletopEnv("D", static_size=0, gripper_size=0) as e:
        assert e.reset()["rgb_obs"] == {}


def test_relative_action_moves_tcp_by_two_cm_per_unit(env):
    env.reset(*sc.state_for_initial_condition("D", COND0))
    start = env.get_robot_obs()[:3]
    target0 = env.target_pos.copy()
    a = np.array([1.0, 0, -0.5, 0, 0, 0, 1.0])
    for _ in range(5):
        env.step(a)
    np.testing.assert_allclose(env.target_pos - target0, [0.10, 0, -0.05], atol=1e-9)
    for _ in range(25):
        env.step(HOLD)
    np.testing.assert_allclose(env.get_robot_obs()[:3] - start, [0.10, 0, -0.05], atol=3e-3)
    np.testing.assert_array_equal(a, [1.0, 0, -0.5, 0, 0, 0, 1.0])  # caller's array untouched
    yaw0 = env.get_robot_obs()[5]
    for _ in range(4):
        env.step(np.array([0, 0, 0, 0, 0, 1.0, 1.0]))
    for _ in range(15):
        env.step(HOLD)
    assert env.get_robot_obs()[5] - yaw0 == pytest.approx(0.2, abs=0.01)


def test_absolute_and_dict_actions_and_gripper(env):
    env.reset(*sc.state_for_initial_condition("D", COND0))
    goal = np.array([0.05, -0.15, 0.55])
    orn = np.array([np.pi, 0.0, np.pi / 2])
    for _ in range(40):
        env.step((goal, orn, (-1,)))
    r = env.get_robot_obs()
    np.testing.assert_allclose(r[:3], goal, atol=3e-3)
    assert r[14] == -1 and r[6] < 0.01  # closed
    for _ in range(20):
        env.step({"type": "abs", "action": np.r_[goal + np.array([0, 0, 0.03]), orn, 1.0]})
    r = env.get_robot_obs()
    np.testing.assert_allclose(r[:3], goal + np.array([0, 0, 0.03]), atol=3e-3)
    assert r[6] > 0.07  # open
    with pytest.raises(ValueError):
        env.step(np.zeros(6))
    with pytest.raises(ValueError):
        env.step({"type": "joint_rel", "action": np.zeros(8)})


def _press(e: TabletopEnv, value: float, steps: int = 2) -> None:
    """Hold the button at ``value`` with a strong motor (like a finger), then let the spring return."""
    import pybullet as pb

    j = e.table_joints["base__button"]
    e.p.setJointMotorControl2(e.table, j, pb.POSITION_CONTROL, value, force=200)
    for _ in range(steps):
        e.step(HOLD)
    e.p.setJointMotorControl2(e.table, j, pb.POSITION_CONTROL, 0, force=4)
    for _ in range(6):
        e.step(HOLD)


def test_button_edge_and_switch_level(env):
    env.reset(*sc.state_for_initial_condition("D", {**COND0, "led": 0, "lightbulb": 0}))
    _press(env, 0.005)
    assert env.lights["led"] == 0  # below the midpoint: no toggle
    _press(env, 0.02, steps=4)
    assert env.lights["led"] == 1 and env.get_scene_obs()[5] == 1  # one edge, however long the press
    assert env.joint_value("base__button") < 0.005  # spring return
    _press(env, 0.02)
    assert env.lights["led"] == 0
    env.p.resetJointState(env.table, env.table_joints["base__switch"], 0.08)
    env.step(HOLD)
    assert env.lights["lightbulb"] == 1 and env.get_scene_obs()[4] == 1
    env.p.resetJointState(env.table, env.table_joints["base__switch"], 0.01)
    env.step(HOLD)
    assert env.lights["lightbulb"] == 0


def test_pinned_button_bug_needs_two_presses():
    with TabletopEnv("D", static_size=0, gripper_size=0, button_bug=True) as e:
        e.reset(*sc.state_for_initial_condition("D", COND0))  # led = 1
        for expected in (1, 0):  # first press turns an already-on LED "on", the second turns it off
            _press(e, 0.02)
            assert e.lights["led"] == expected


def test_bad_reset_inputs_raise(env):
    with pytest.raises(ValueError, match="scene_obs"):
        env.reset(scene_obs=np.zeros(10))
    bad = np.zeros(24)
    bad[4] = 0.5
    with pytest.raises(ValueError, match="lightbulb"):
        env.reset(scene_obs=bad)
    with pytest.raises(ValueError, match="scene"):
        TabletopEnv("E")


def test_scenes_differ_in_layout_blocks_and_look():
    lays = [sc.get_layout(s) for s in sc.SCENES]
    assert len({(lay.cabinet_x, lay.drawer_x, lay.button_x, lay.switch_x) for lay in lays}) == 4
    assert len({lay.table_rgb for lay in lays}) == 4
    assert len({tuple(lay.block_size.values()) for lay in lays}) == 4
    cond = {**COND0, "red_block": "table"}
    images, blue = [], []
    for s in ("A", "D"):
        with TabletopEnv(s, static_size=48, gripper_size=0) as e:
            obs = e.reset(*sc.state_for_initial_condition(s, cond))
            images.append(obs["rgb_obs"]["rgb_static"].astype(int))
            blue.append(e.p.getCollisionShapeData(e.blocks["block_blue"], -1)[0][3])
    assert np.abs(images[0] - images[1]).mean() > 5
    np.testing.assert_allclose(blue[0], sc.BLOCK_SIZES["big"], atol=1e-6)  # scene A: big blue block
    np.testing.assert_allclose(blue[1], sc.BLOCK_SIZES["small"], atol=1e-6)  # scene D: small blue block
