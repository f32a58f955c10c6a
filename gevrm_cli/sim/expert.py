"""Scripted experts for the 34 CALVIN tasks: privileged waypoint plans followed with relative actions.

`ScriptedExpert(env)` reads the true state of a `TabletopEnv` (block poses, joint values, the layout),
builds a plan of top-down TCP waypoints for the task when it first acts, and turns each waypoint into
CALVIN relative actions (at most 0.02 m / 0.05 rad per step, gripper ±1). When a plan ends without the
oracle (`sim.tasks`) reporting success it replans (at most ``retries`` times), e.g. a second button press
under the pinned button bug.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from gevrm_cli.sim import scene as sc
from gevrm_cli.sim.env import MAX_REL_ORN, MAX_REL_POS, TabletopEnv
from gevrm_cli.sim.tasks import Tasks
from gevrm_cli.task_table import TASK_NAMES

SAFE_Z = 0.60  # travel height of the TCP when carrying a block
GRASP_DZ = -0.008  # TCP below the block centre when closing (fingertips stay above the surface)
OPEN, CLOSE = 1.0, -1.0
COLOR_BLOCKS = {c: f"block_{c}" for c in ("red", "blue", "pink")}  # the colour a task names
CARRY = 0.45  # speed fraction while carrying: faster sideways moves let the 1 kg blocks slip out


@dataclass
class _Step:
    kind: str  # "move" | "hold"
    pos: np.ndarray | None = None
    yaw: float | None = None
    g: float = OPEN
    tol: float = 0.008
    speed: float = 0.8  # fraction of the maximal relative action
    n: int = 0  # hold steps, or extra step budget for moves


def _dz(p: np.ndarray, dz: float) -> np.ndarray:
    """``p`` raised by ``dz`` along z."""
    return np.asarray(p, dtype=float) + np.array([0.0, 0.0, dz])


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _yaw_of(quat) -> float:
    x, y, z, w = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class ScriptedExpert:
    """Privileged scripted policy for one env; ``reset(task)`` then ``act(obs)`` until ``done``."""

    def __init__(self, env: TabletopEnv, retries: int = 2) -> None:
        self.env = env
        self.retries = retries
        self.oracle = Tasks()
        self.task: str | None = None
        self.done = True
        self._plan: list[_Step] = []
        self._i = 0
        self._k = 0
        self._budget = 0
        self._start_info: dict | None = None
        self._tries = 0

    def reset(self, task: str) -> None:
        """Start expert control for ``task`` (one of `TASK_NAMES`) from the env's current state."""
        if task not in TASK_NAMES:
            raise ValueError(f"task={task!r}: not a CALVIN task")
        self.task = task
        self.done = False
        self._plan = []
        self._i = self._k = 0
        self._start_info = None
        self._tries = 0

    # ------------------------------------------------------------------ acting

    def act(self, obs: dict | None = None) -> np.ndarray:
        """The next 7-d relative action (CALVIN scale); zero motion with the last gripper once done."""
        env = self.env
        if self.task is None:
            raise RuntimeError("call reset(task) before act()")
        if self._start_info is None:
            self._start_info = env.get_info()
            self._plan = self._make_plan(self.task)
        while self._i < len(self._plan):
            step = self._plan[self._i]
            a = self._step_action(step)
            if a is not None:
                return a
            self._i, self._k = self._i + 1, 0
        # plan exhausted: replan if the task is not solved yet
        solved = self.oracle.get_task_info_for_set(self._start_info, env.get_info(), {self.task})
        if not solved and self._tries < self.retries:
            self._tries += 1
            self._plan, self._i, self._k = self._make_plan(self.task), 0, 0
            if self._plan:
                return self.act(obs)
        self.done = True
        return np.array([0, 0, 0, 0, 0, 0, env.gripper_action], dtype=float)

    def _step_action(self, step: _Step) -> np.ndarray | None:
        env = self.env
        self._k += 1
        if step.kind == "hold":
            if self._k > step.n:
                return None
            return np.array([0, 0, 0, 0, 0, 0, step.g])
        tcp = env.get_robot_obs()[:3]
        yaw = env.target_orn[2] if step.yaw is None else step.yaw
        want_orn = np.array([np.pi, 0.0, yaw])
        d_orn = _wrap(want_orn - env.target_orn)
        d_pos = step.pos - env.target_pos
        if self._k == 1:  # step budget from the distance at the start of this move
            self._budget = max(int(np.linalg.norm(d_pos) / (MAX_REL_POS * step.speed)) + 25, 40) + step.n
        reached = np.linalg.norm(tcp - step.pos) < step.tol and np.all(np.abs(d_orn) < 0.03)
        if reached or self._k > self._budget:
            return None
        rel_pos = np.clip(d_pos / MAX_REL_POS, -step.speed, step.speed)
        rel_orn = np.clip(d_orn / MAX_REL_ORN, -1.0, 1.0)
        return np.array([*rel_pos, *rel_orn, step.g])

    # ------------------------------------------------------------------ plans

    def _block(self, name: str) -> tuple[np.ndarray, float]:
        pos, orn = self.env.p.getBasePositionAndOrientation(self.env.blocks[name])
        return np.array(pos), _yaw_of(orn)

    def _grasp_yaw(self, block_yaw: float, ref: float = np.pi / 2, name: str | None = None) -> float:
        # fingers close along the TCP y axis, i.e. world (sin yaw, -cos yaw): align it with the block's
        # short axis, yaw = block_yaw + k*pi, the k closest to the reference (the arm's comfortable
        # yaw). Blocks no longer than 6 cm fit the 8 cm opening either way, so k*pi/2 will do.
        step = np.pi
        if name is not None and self.env.layout.block_dims(name)[0] <= 0.06:
            step = np.pi / 2
        cands = block_yaw + step * np.arange(-6, 7)
        return float(cands[np.argmin(np.abs(cands - ref))])

    def _held_block(self) -> str | None:
        """The block touching only the robot (grasped in the air), if any."""
        robot = self.env.robot
        for name, uid in self.env.blocks.items():
            bodies = {c[2] for c in self.env.p.getContactPoints(bodyA=uid)}
            if bodies == {robot}:
                return name
        return None

    def _pick(self, name: str, lift: float = 0.10, yaw: float | None = None) -> list[_Step]:
        pos, byaw = self._block(name)
        yaw = self._grasp_yaw(byaw, name=name) if yaw is None else yaw
        above = _dz(pos, 0.10)
        grasp = _dz(pos, GRASP_DZ)
        return [
            _Step("move", above, yaw, OPEN, tol=0.01),
            _Step("move", grasp, yaw, OPEN, tol=0.006, speed=0.5),
            _Step("hold", g=CLOSE, n=10),
            _Step("move", _dz(pos, lift), yaw, CLOSE, tol=0.01, speed=0.5),
        ]

    def _place_at(
        self, xyz: np.ndarray, travel_z: float = SAFE_Z, approach_y: float | None = None
    ) -> list[_Step]:
        """Carry the held block up, over to ``xyz`` (via ``approach_y`` in front of it), lower and release."""
        tcp = self.env.get_robot_obs()[:3]
        yaw = float(self.env.target_orn[2])
        up = np.array([tcp[0], tcp[1], max(travel_z, tcp[2])])
        via = []
        if approach_y is not None:
            up[1] = min(up[1], approach_y)
            via = [_Step("move", np.array([xyz[0], approach_y, up[2]]), yaw, CLOSE, tol=0.015, speed=CARRY)]
        return [
            _Step("move", up, yaw, CLOSE, tol=0.015, speed=CARRY),
            *via,
            _Step("move", np.array([xyz[0], xyz[1], up[2]]), yaw, CLOSE, tol=0.015, speed=CARRY),
            _Step("move", np.asarray(xyz, dtype=float), yaw, CLOSE, tol=0.01, speed=0.4),
            _Step("hold", g=OPEN, n=10),
            _Step("move", np.array([xyz[0], xyz[1], xyz[2] + 0.10]), yaw, OPEN, tol=0.015),
        ]

    def _press(self, start: np.ndarray, end: np.ndarray, yaw: float, up: float = 0.08) -> list[_Step]:
        """Closed gripper: go above ``start``, descend, slide to ``end``, retreat up."""
        return [
            _Step("move", _dz(start, up), yaw, CLOSE, tol=0.012),
            _Step("move", start, yaw, CLOSE, tol=0.008, speed=0.6),
            _Step("move", end, yaw, CLOSE, tol=0.01, speed=0.5, n=10),
            _Step("move", _dz(end, up), yaw, CLOSE, tol=0.015),
        ]

    def _free_table_spot(self, exclude: str) -> np.ndarray:
        lay = self.env.layout
        others = [self._block(b)[0][:2] for b in sc.BLOCKS if b != exclude]
        (x0, y0), (x1, y1) = lay.table_area
        cands = [np.array(s) for s in lay.table_slots] + [
            np.array([x, y]) for x in np.linspace(x0, x1, 6) for y in np.linspace(y0, y1, 3)
        ]
        for c in cands:
            far_blocks = all(np.linalg.norm(c - o) > 0.09 for o in others)
            far_button = np.hypot(c[0] - lay.button_x, c[1] - sc.BUTTON_Y) > 0.08
            if far_blocks and far_button:
                return np.array([c[0], c[1], sc.TABLE_Z + 0.025])
        return np.array([*cands[0], sc.TABLE_Z + 0.025])

    def _free_shelf_spot(self) -> np.ndarray:
        """A spot on the uncovered part of the shelf, as far as possible from blocks already there."""
        lay, v = self.env.layout, self.env.joint_value("base__slide")
        door_c = lay.cabinet_x + sc.COMPARTMENT_DX - v
        if v > sc.SLIDER_LEFT_VALUE / 2:  # door covers the left: the right part is open
            lo, hi = door_c + 0.15, lay.cabinet_x + sc.CAB_HALF - 0.01
        else:
            lo, hi = lay.cabinet_x - sc.CAB_HALF + 0.01, door_c - 0.15
        held = self._held_block()
        others = [self._block(b)[0] for b in sc.BLOCKS if b != held]
        shelf = [p for p in others if p[1] > sc.CAB_Y[0] - 0.02 and p[2] > sc.PLANK_Z]
        # the hand reaches 0.1 m either side along its finger axis (x here): keep it off the door
        lo, hi = (lo + 0.045, hi - 0.105) if v <= sc.SLIDER_LEFT_VALUE / 2 else (lo + 0.105, hi - 0.045)
        cands = np.linspace(lo, hi, 9)
        best = max(
            cands, key=lambda x: min([abs(x - p[0]) for p in shelf] + [1.0]) - 0.1 * abs(x - (lo + hi) / 2)
        )
        return np.array([best, sc.SLOT_Y - 0.01, sc.PLANK_Z + 0.032])

    def _make_plan(self, task: str) -> list[_Step]:
        parts = task.split("_")
        if task.startswith("rotate_"):
            return self._plan_rotate(COLOR_BLOCKS[parts[1]], left=parts[3] == "left")
        if task.startswith("push_") and task != "push_into_drawer":
            return self._plan_push(COLOR_BLOCKS[parts[1]], right=parts[3] == "right")
        if task in ("move_slider_left", "move_slider_right"):
            return self._plan_slider(left=task == "move_slider_left")
        if task in ("open_drawer", "close_drawer"):
            return self._plan_drawer(opening=task == "open_drawer")
        if task.startswith("lift_"):
            return self._pick(COLOR_BLOCKS[parts[1]], lift=0.10 if parts[3] != "slider" else 0.08)
        if task in ("place_in_slider", "place_in_drawer"):
            return self._plan_place(in_slider=task == "place_in_slider")
        if task == "stack_block":
            return self._plan_stack()
        if task == "unstack_block":
            return self._plan_unstack()
        if task in ("turn_on_lightbulb", "turn_off_lightbulb"):
            return self._plan_switch(on=task == "turn_on_lightbulb")
        if task in ("turn_on_led", "turn_off_led"):
            return self._plan_button()
        if task == "push_into_drawer":
            return self._plan_push_into_drawer()
        raise ValueError(f"no expert for task {task!r}")

    def _plan_rotate(self, name: str, left: bool) -> list[_Step]:
        pos, byaw = self._block(name)
        ang = np.deg2rad(85) * (1 if left else -1)
        yaw = self._grasp_yaw(byaw, ref=np.pi / 2 - ang / 2, name=name)
        return [
            *self._pick(name, lift=0.02, yaw=yaw)[:3],
            _Step("move", _dz(pos, 0.015), yaw, CLOSE, tol=0.01, speed=0.5),
            _Step("move", _dz(pos, 0.015), yaw + ang, CLOSE, tol=0.01, speed=0.5),
            _Step("move", _dz(pos, GRASP_DZ + 0.002), yaw + ang, CLOSE, tol=0.008, speed=0.4),
            _Step("hold", g=OPEN, n=8),
            _Step("move", _dz(pos, 0.10), yaw + ang, OPEN, tol=0.015),
        ]

    def _plan_push(self, name: str, right: bool) -> list[_Step]:
        pos, byaw = self._block(name)
        lx, ly, _ = self.env.layout.block_dims(name)
        half_x = abs(np.cos(byaw)) * lx / 2 + abs(np.sin(byaw)) * ly / 2
        s = 1.0 if right else -1.0
        z = sc.TABLE_Z + 0.016
        start = np.array([pos[0] - s * (half_x + 0.03), pos[1], z])
        end = np.array([pos[0] + s * 0.135, pos[1], z])
        # yaw pi/2 keeps the hand's long side along x, away from the cabinet door and its handle
        return self._press(start, end, yaw=np.pi / 2)

    def _plan_slider(self, left: bool) -> list[_Step]:
        v = self.env.joint_value("base__slide")
        hx = self.env.layout.cabinet_x + sc.COMPARTMENT_DX - v  # handle x
        z, y = sc.PLANK_Z + 0.07, sc.DOOR_HANDLE_Y + 0.015
        if left:
            start, end = np.array([hx + 0.035, y, z]), np.array([hx + 0.035 - (0.29 - v), y, z])
        else:
            start, end = np.array([hx - 0.035, y, z]), np.array([hx - 0.035 + v + 0.005, y, z])
        return self._press(start, end, yaw=np.pi / 2, up=0.10)

    def _plan_drawer(self, opening: bool) -> list[_Step]:
        v = self.env.joint_value("base__drawer")
        x = self.env.layout.drawer_x
        face_y, bar_y = sc.DRAWER_FACE_Y - v, sc.DRAWER_HANDLE_Y - v
        z = sc.DRAWER_HANDLE_Z - 0.003
        if opening:
            gap = (face_y + bar_y + 0.006) / 2
            start, end = np.array([x, gap, z]), np.array([x, gap - (sc.DRAWER_RANGE - v) - 0.01, z])
        else:
            start = np.array([x, bar_y - 0.035, z])
            end = np.array([x, start[1] + v + 0.005, z])
        return self._press(start, end, yaw=np.pi / 2, up=0.10)

    def _plan_place(self, in_slider: bool) -> list[_Step]:
        if self._held_block() is None:
            return []
        if in_slider:
            # enter the open compartment from the front, above and clear of the door and its handle
            return self._place_at(self._free_shelf_spot(), travel_z=0.62, approach_y=-0.10)
        v = self.env.joint_value("base__drawer")
        y = sc.DRAWER_FACE_Y - v + 0.11
        return self._place_at(
            np.array([self.env.layout.drawer_x, y, sc.DRAWER_FLOOR_Z + 0.035]), travel_z=0.56
        )

    def _plan_stack(self) -> list[_Step]:
        held = self._held_block()
        if held is None:
            return []
        others = [b for b in sc.BLOCKS if b != held]
        tops = [(b, self._block(b)[0]) for b in others]
        on_table = [(b, p) for b, p in tops if abs(p[2] - (sc.TABLE_Z + 0.02)) < 0.01] or tops
        tcp = self.env.get_robot_obs()[:3]
        _, target = min(on_table, key=lambda bp: np.linalg.norm(bp[1][:2] - tcp[:2]))
        return self._place_at(_dz(target, 0.045))

    def _plan_unstack(self) -> list[_Step]:
        top = max(sc.BLOCKS, key=lambda b: self._block(b)[0][2])
        spot = self._free_table_spot(top)
        plan = self._pick(top, lift=0.08)
        pos = self._block(top)[0]
        yaw = self._grasp_yaw(self._block(top)[1], name=top)
        up = _dz(pos, 0.08)
        return [
            *plan,
            _Step("move", np.array([spot[0], spot[1], up[2]]), yaw, CLOSE, tol=0.015),
            _Step("move", spot, yaw, CLOSE, tol=0.01, speed=0.4),
            _Step("hold", g=OPEN, n=8),
            _Step("move", _dz(spot, 0.10), yaw, OPEN, tol=0.015),
        ]

    def _plan_switch(self, on: bool) -> list[_Step]:
        lay = self.env.layout
        v = self.env.joint_value("base__switch")
        d = lay.switch_dir
        kx = lay.switch_x + d * v
        z, y = sc.TABLE_Z + 0.03, sc.SWITCH_Y
        off = sc.SWITCH_KNOB[0] / 2 + 0.02
        if on:
            start = np.array([kx - d * off, y, z])
            end = np.array([lay.switch_x + d * (0.085 - off), y, z])
        else:
            start = np.array([kx + d * off, y, z])
            end = np.array([lay.switch_x + d * (0.003 + off), y, z])
        # yaw pi/2: the hand's long side runs along x, clear of the cabinet door behind the switch
        return self._press(start, end, yaw=np.pi / 2)

    def _plan_button(self) -> list[_Step]:
        lay = self.env.layout
        top = np.array([lay.button_x, sc.BUTTON_Y, sc.TABLE_Z + 0.035])
        down = np.array([lay.button_x, sc.BUTTON_Y, sc.TABLE_Z + 0.004])
        return [
            _Step("move", _dz(top, 0.05), None, CLOSE, tol=0.012),
            _Step("move", down, None, CLOSE, tol=0.004, speed=0.4, n=5),
            _Step("move", _dz(top, 0.05), None, CLOSE, tol=0.015),
        ]

    def _plan_push_into_drawer(self) -> list[_Step]:
        on_table = [b for b in sc.BLOCKS if abs(self._block(b)[0][2] - (sc.TABLE_Z + 0.02)) < 0.01]
        if not on_table:
            return []
        name = on_table[0]
        v = self.env.joint_value("base__drawer")
        y = sc.DRAWER_FACE_Y - v + 0.11
        pick = self._pick(name, lift=0.12)
        pos, byaw = self._block(name)
        yaw = self._grasp_yaw(byaw, name=name)
        drop = np.array([self.env.layout.drawer_x, y, sc.DRAWER_FLOOR_Z + 0.06])
        return [
            *pick,
            _Step("move", np.array([drop[0], drop[1], pos[2] + 0.12]), yaw, CLOSE, tol=0.015),
            _Step("move", drop, yaw, CLOSE, tol=0.012, speed=0.5),
            _Step("hold", g=OPEN, n=10),
            _Step("move", _dz(drop, 0.12), yaw, OPEN, tol=0.015),
        ]


def expert_subtask(
    env: TabletopEnv,
    expert: ScriptedExpert,
    task: str,
    obs: dict,
    max_steps: int,
    settle_steps: int = 90,
    noise: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Iterator[tuple[dict, np.ndarray, dict, bool]]:
    """Roll ``expert`` through ``task`` from ``obs``: yields ``(obs, action, next_obs, solved)`` per
    step, where ``solved`` is True on the one step after which the oracle first reports
    ``task``. That step's ``obs`` is the last frame of the language window `gevrm collect` writes
    (its end is exclusive), i.e. the goal a policy trained with ``goal: last`` sees; oracle goals in
    evaluation stop on the same step, so the two are one frame by construction.

    Stops when the expert is done, more than ``settle_steps`` steps after success, or after
    ``max_steps``. ``noise(action)`` gives the action actually executed (DART-style collection; the
    expert's clean ``action`` is what gets recorded)."""
    expert.reset(task)
    oracle = Tasks()
    start_info = env.get_info()
    solved_at: int | None = None
    for t in range(max_steps):
        action = expert.act(obs)
        nxt, _, _, info = env.step(action if noise is None else noise(action))
        solved = solved_at is None and bool(oracle.get_task_info_for_set(start_info, info, {task}))
        if solved:
            solved_at = t
        yield obs, action, nxt, solved
        obs = nxt
        if expert.done or (solved_at is not None and t - solved_at > settle_steps):
            return
