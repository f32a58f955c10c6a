"""CALVIN's task oracle (calvin_env ``Tasks`` with ``new_playtable_tasks.yaml``), ported to our env.

Each of the 34 tasks is judged on two ``env.get_info()`` dicts: the state when the subtask started and
the current state, with CALVIN's thresholds (docs/calvin.md §2.5). The table of tasks and their arguments
(``name: [fn_name, *args]``, ids 0-33) is `gevrm_cli.task_table`, shared with the calvin_env adapter.
Deliberately kept: the ``push_object_into`` "robot not touching" clause that is always true in calvin_env (a bug there).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from functools import partial
from typing import Any

import numpy as np

from gevrm_cli.task_table import TASK_SPECS


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a pybullet quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_euler_xyz(r: np.ndarray) -> np.ndarray:
    """scipy's ``Rotation.as_euler('xyz', degrees=True)`` (extrinsic x-y-z) for a rotation matrix."""
    y = np.arcsin(np.clip(-r[2, 0], -1.0, 1.0))
    if abs(r[2, 0]) < 1 - 1e-9:
        x = np.arctan2(r[2, 1], r[2, 2])
        z = np.arctan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: scipy puts the whole angle in the third axis too
        x = 0.0
        z = np.arctan2(-r[0, 1], r[1, 1])
    return np.degrees(np.array([x, y, z]))


def _bodies(contacts: Iterable) -> set[int]:
    return {c[2] for c in contacts}


def _pairs(contacts: Iterable) -> set[tuple[int, int]]:
    return {(c[2], c[4]) for c in contacts}


class Tasks:
    """calvin_env's ``Tasks``: ``get_task_info(start_info, end_info) -> set of solved task names``."""

    def __init__(self, tasks: dict[str, list[Any]] | None = None) -> None:
        tasks = TASK_SPECS if tasks is None else tasks
        self.tasks: dict[str, Callable[[dict, dict], bool]] = {
            name: partial(getattr(self, spec[0]), *spec[1:]) for name, spec in tasks.items()
        }
        self.task_to_id = {name: i for i, name in enumerate(tasks)}
        self.id_to_task = {i: name for name, i in self.task_to_id.items()}

    def get_task_info(self, start_info: dict, end_info: dict) -> set[str]:
        """All tasks solved between ``start_info`` and ``end_info``."""
        return {name for name, fn in self.tasks.items() if fn(start_info=start_info, end_info=end_info)}

    def get_task_info_for_set(self, start_info: dict, end_info: dict, task_filter: Iterable[str]) -> set[str]:
        """The tasks in ``task_filter`` solved between ``start_info`` and ``end_info``."""
        return {name for name in task_filter if self.tasks[name](start_info=start_info, end_info=end_info)}

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    # --- the oracle functions (names and defaults as in calvin_env/envs/tasks.py)

    @staticmethod
    def rotate_object(
        obj_name: str,
        z_degrees: float,
        x_y_threshold: float = 30,
        z_threshold: float = 180,
        movement_threshold: float = 0.1,
        start_info: dict | None = None,
        end_info: dict | None = None,
    ) -> bool:
        s = start_info["scene_info"]["movable_objects"][obj_name]
        e = end_info["scene_info"]["movable_objects"][obj_name]
        r = quat_to_matrix(e["current_orn"]) @ quat_to_matrix(s["current_orn"]).T
        x, y, z = matrix_to_euler_xyz(r)
        moved = np.linalg.norm(np.asarray(e["current_pos"]) - np.asarray(s["current_pos"]))
        robot = start_info["robot_info"]["uid"]
        resting = len(_bodies(e["contacts"]) - {robot}) > 0
        if moved > movement_threshold or abs(x) >= x_y_threshold or abs(y) >= x_y_threshold or not resting:
            return False
        if z_degrees > 0:
            return z_degrees < z < z_threshold
        return -z_threshold < z < z_degrees

    @staticmethod
    def push_object(
        obj_name: str, x_direction: float, y_direction: float, start_info=None, end_info=None
    ) -> bool:
        s = start_info["scene_info"]["movable_objects"][obj_name]
        e = end_info["scene_info"]["movable_objects"][obj_name]
        robot = start_info["robot_info"]["uid"]
        ps = {c for c in _pairs(s["contacts"]) if c[0] != robot}
        pe = {c for c in _pairs(e["contacts"]) if c[0] != robot}
        if not ps or not pe or not ps <= pe:
            return False
        dx = e["current_pos"][0] - s["current_pos"][0]
        dy = e["current_pos"][1] - s["current_pos"][1]
        ok = True
        if x_direction > 0:
            ok &= dx > x_direction
        elif x_direction < 0:
            ok &= dx < x_direction
        if y_direction > 0:
            ok &= dy > y_direction
        elif y_direction < 0:
            ok &= dy < y_direction
        return bool(ok)

    @staticmethod
    def move_door_rel(joint_name: str, threshold: float, start_info=None, end_info=None) -> bool:
        s = start_info["scene_info"]["doors"][joint_name]["current_state"]
        e = end_info["scene_info"]["doors"][joint_name]["current_state"]
        d = e - s
        return bool(d > threshold) if threshold > 0 else bool(d < threshold)

    @staticmethod
    def lift_object(
        obj_name, z_offset, surface_body=None, surface_link=None, start_info=None, end_info=None
    ) -> bool:
        s = start_info["scene_info"]["movable_objects"][obj_name]
        e = end_info["scene_info"]["movable_objects"][obj_name]
        robot = start_info["robot_info"]["uid"]
        dz = e["current_pos"][2] - s["current_pos"][2]
        bodies_e = _bodies(e["contacts"])
        if not (dz > z_offset and robot in bodies_e and len(bodies_e) == 1):
            return False
        if surface_body is None:
            return True
        fixed = start_info["scene_info"]["fixed_objects"][surface_body]
        return (fixed["uid"], fixed["links"][surface_link]) in _pairs(s["contacts"])

    @staticmethod
    def place_object(dest_body: str, dest_link: str, start_info=None, end_info=None) -> bool:
        robot = start_info["robot_info"]["uid"]
        touching = _bodies(start_info["robot_info"]["contacts"])
        movable = start_info["scene_info"]["movable_objects"]
        uids = {v["uid"]: k for k, v in movable.items()}
        if len(touching) != 1:
            return False
        uid = next(iter(touching))
        if uid not in uids:
            return False
        name = uids[uid]
        if _bodies(movable[name]["contacts"]) != {robot}:
            return False
        if uid in _bodies(end_info["robot_info"]["contacts"]):
            return False
        fixed = end_info["scene_info"]["fixed_objects"][dest_body]
        e = end_info["scene_info"]["movable_objects"][name]
        return (fixed["uid"], fixed["links"][dest_link]) in _pairs(e["contacts"])

    @staticmethod
    def stack_objects(max_vel: float = 1, start_info=None, end_info=None) -> bool:
        s_objs = start_info["scene_info"]["movable_objects"]
        e_objs = end_info["scene_info"]["movable_objects"]
        uids = {v["uid"] for v in s_objs.values()}
        for name, s in s_objs.items():
            e = e_objs[name]
            bs, be = _bodies(s["contacts"]), _bodies(e["contacts"])
            still = np.all(np.abs(e["current_lin_vel"]) < max_vel) and np.all(
                np.abs(e["current_ang_vel"]) < max_vel
            )
            if not (bs & uids) and (be & uids) and be <= uids and still:
                return True
        return False

    @staticmethod
    def unstack_objects(max_vel: float = 1, start_info=None, end_info=None) -> bool:
        s_objs = start_info["scene_info"]["movable_objects"]
        e_objs = end_info["scene_info"]["movable_objects"]
        uids = {v["uid"] for v in s_objs.values()}
        for name, s in s_objs.items():
            e = e_objs[name]
            bs, be = _bodies(s["contacts"]), _bodies(e["contacts"])
            still = np.all(np.abs(s["current_lin_vel"]) < max_vel) and np.all(
                np.abs(s["current_ang_vel"]) < max_vel
            )
            if (bs & uids) and bs <= uids and still and not (be & uids):
                return True
        return False

    @staticmethod
    def toggle_light(
        light_name: str, start_state: int, end_state: int, start_info=None, end_info=None
    ) -> bool:
        s = start_info["scene_info"]["lights"][light_name]["logical_state"]
        e = end_info["scene_info"]["lights"][light_name]["logical_state"]
        return s == start_state and e == end_state

    @staticmethod
    def push_object_into(
        obj_names, src_body, src_link, dest_body, dest_link, start_info=None, end_info=None
    ) -> bool:
        src = start_info["scene_info"]["fixed_objects"][src_body]
        dest = end_info["scene_info"]["fixed_objects"][dest_body]
        src_pair = (src["uid"], src["links"][src_link])
        dest_pair = (dest["uid"], dest["links"][dest_link])
        for name in obj_names:
            s = start_info["scene_info"]["movable_objects"][name]
            e = end_info["scene_info"]["movable_objects"][name]
            ps = _pairs(s["contacts"])
            # calvin_env compares the robot uid with (uid, link) pairs here, so that clause is always true
            if len(ps) == 1 and src_pair in ps and dest_pair in _pairs(e["contacts"]):
                return True
        return False
