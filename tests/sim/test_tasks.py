"""The ported CALVIN oracle on hand-made info dicts (no simulator): thresholds and contact rules."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from gevrm_cli.sim.tasks import Tasks, matrix_to_euler_xyz, quat_to_matrix
from gevrm_cli.task_table import TASK_NAMES

ROBOT, TABLE, RED, BLUE, PINK = 2, 1, 3, 4, 5
LINKS = {"base_link": -1, "slide_link": 0, "drawer_link": 1, "plank_link": 6}


def _c(other: int, link: int = -1) -> tuple:
    return (0, 0, other, -1, link)


def _info(**over) -> dict:
    blocks = {}
    for name, uid, x in (("block_red", RED, 0.0), ("block_blue", BLUE, 0.2), ("block_pink", PINK, -0.2)):
        blocks[name] = {
            "current_pos": np.array([x, -0.1, 0.46]),
            "current_orn": np.array([0, 0, 0, 1.0]),
            "current_lin_vel": np.zeros(3),
            "current_ang_vel": np.zeros(3),
            "contacts": (_c(TABLE),),
            "uid": uid,
        }
    info = {
        "robot_info": {"uid": ROBOT, "contacts": ()},
        "scene_info": {
            "fixed_objects": {"table": {"uid": TABLE, "links": dict(LINKS), "contacts": ()}},
            "movable_objects": blocks,
            "doors": {"base__slide": {"current_state": 0.0}, "base__drawer": {"current_state": 0.0}},
            "buttons": {"base__button": {"joint_state": 0.0, "logical_state": 0}},
            "switches": {"base__switch": {"joint_state": 0.0, "logical_state": 0}},
            "lights": {"lightbulb": {"logical_state": 0}, "led": {"logical_state": 0}},
        },
    }
    for path, value in over.items():
        d = info
        keys = path.split("__")
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return info


def _quat_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg) / 2
    return np.array([0, 0, np.sin(a), np.cos(a)])


@pytest.fixture(scope="module")
def oracle():
    return Tasks()


def test_task_names_are_calvins_34_in_order():
    assert len(TASK_NAMES) == 34
    assert TASK_NAMES[:2] == ("rotate_red_block_right", "rotate_red_block_left")
    assert TASK_NAMES[12:16] == ("move_slider_left", "move_slider_right", "open_drawer", "close_drawer")
    assert TASK_NAMES[-1] == "push_into_drawer" and Tasks().task_to_id["stack_block"] == 27


def test_euler_matches_scipy():
    rot = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(
            matrix_to_euler_xyz(quat_to_matrix(q)), rot.from_quat(q).as_euler("xyz", degrees=True), atol=1e-6
        )


def test_nothing_changed_solves_nothing(oracle):
    s = _info()
    assert oracle.get_task_info(s, copy.deepcopy(s)) == set()


def test_doors_and_lights(oracle):
    s = _info()
    e = _info(
        scene_info__doors={"base__slide": {"current_state": 0.16}, "base__drawer": {"current_state": 0.13}}
    )
    assert oracle.get_task_info(s, e) == {"move_slider_left", "open_drawer"}
    e = _info(
        scene_info__doors={"base__slide": {"current_state": 0.14}, "base__drawer": {"current_state": 0.11}}
    )
    assert oracle.get_task_info(s, e) == set()
    e = _info(scene_info__lights={"lightbulb": {"logical_state": 1}, "led": {"logical_state": 1}})
    assert oracle.get_task_info(s, e) == {"turn_on_lightbulb", "turn_on_led"}
    assert oracle.get_task_info_for_set(s, e, {"turn_on_led", "open_drawer"}) == {"turn_on_led"}


def test_lift_needs_only_robot_contact_and_start_surface(oracle):
    s = _info()
    e = _info()
    e["scene_info"]["movable_objects"]["block_red"].update(
        current_pos=np.array([0, -0.1, 0.52]), contacts=(_c(ROBOT),)
    )
    assert oracle.get_task_info(s, e) == {"lift_red_block_table"}
    e["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(ROBOT), _c(TABLE))
    assert "lift_red_block_table" not in oracle.get_task_info(s, e)  # still brushing the table
    s2 = _info()
    s2["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(TABLE, LINKS["plank_link"]),)
    e["scene_info"]["movable_objects"]["block_red"].update(
        current_pos=np.array([0, -0.1, 0.495]), contacts=(_c(ROBOT),)
    )
    assert oracle.get_task_info(s2, e) == {"lift_red_block_slider"}  # 0.035 > 0.03 from the shelf


def test_push_and_rotate_thresholds(oracle):
    s = _info()
    e = _info()
    e["scene_info"]["movable_objects"]["block_blue"]["current_pos"] = np.array([0.31, -0.1, 0.46])
    assert oracle.get_task_info(s, e) == {"push_blue_block_right"}
    e["scene_info"]["movable_objects"]["block_blue"]["contacts"] = (_c(TABLE, LINKS["plank_link"]),)
    assert oracle.get_task_info(s, e) == set()  # left its surface
    e = _info()
    e["scene_info"]["movable_objects"]["block_pink"]["current_orn"] = _quat_z(-70)
    assert oracle.get_task_info(s, e) == {"rotate_pink_block_right"}
    e["scene_info"]["movable_objects"]["block_pink"]["current_orn"] = _quat_z(50)
    assert oracle.get_task_info(s, e) == set()
    e["scene_info"]["movable_objects"]["block_pink"]["current_orn"] = _quat_z(75)
    e["scene_info"]["movable_objects"]["block_pink"]["contacts"] = (_c(ROBOT),)
    assert oracle.get_task_info(s, e) == set()  # must rest on something other than the robot


def test_place_stack_unstack_push_into(oracle):
    s = _info(robot_info__contacts=(_c(RED),))
    s["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(ROBOT),)
    e = _info()
    e["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(TABLE, LINKS["drawer_link"]),)
    assert oracle.get_task_info_for_set(s, e, {"place_in_drawer", "place_in_slider"}) == {"place_in_drawer"}
    e["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(BLUE),)
    assert "stack_block" in oracle.get_task_info(s, e)
    e["scene_info"]["movable_objects"]["block_red"]["current_lin_vel"] = np.array([0, 0, -1.5])
    assert "stack_block" not in oracle.get_task_info(s, e)  # still falling
    s = _info()
    s["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(BLUE),)
    e = _info()
    e["scene_info"]["movable_objects"]["block_red"]["contacts"] = (_c(ROBOT),)
    assert "unstack_block" in oracle.get_task_info(s, e)
    s, e = _info(), _info()
    e["scene_info"]["movable_objects"]["block_blue"]["contacts"] = (_c(TABLE, LINKS["drawer_link"]),)
    assert oracle.get_task_info(s, e) == {"push_into_drawer"}
