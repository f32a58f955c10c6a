"""A CALVIN-compatible pybullet tabletop: Franka Panda at a desk with drawer, sliding door, button/LED,
switch/light bulb and three blocks (red, blue, pink), in scenes A-D.

Scene layout (world frame, metres; see `sim.scene` for every number):

* desk top at z = 0.44 spanning x in [-0.55, 0.55], y in [-0.20, 0.22]; robot base at (-0.34, -0.46, 0.24)
  in front of the desk (CALVIN's, docs/calvin.md §3.6), so the fixed evaluation ``robot_obs`` of
  docs/calvin.md §2.4 puts the TCP at the same pose as in CALVIN.
* a cabinet on the back of the desk with two compartments (left/right of ``cabinet_x``) on a shelf
  (``plank_link``, z = 0.46) and a sliding door (joint ``base__slide``, 0 = door covers the right
  compartment, 0.28 = covers the left one, like CALVIN's "right"/"left").
* a drawer under the desk front (``base__drawer``, 0 closed, 0.22 open towards the robot).
* a red push button on the desk (``base__button``, spring return, each press toggles the green LED on
  top of the cabinet) and a yellow sliding switch (``base__switch``; the light bulb is on while the
  switch is past its midpoint).

Mapping to CALVIN: ``robot_obs`` (15) and ``scene_obs`` (24) use CALVIN's index layout (docs/calvin.md §1.3,
§1.4); ``get_info()`` returns CALVIN's info dict (same keys, uids, link maps and pybullet contact tuples,
docs/calvin.md §3.4), so the ported oracle (`sim.tasks`) judges episodes exactly as CALVIN's would. Actions
are CALVIN's: a 7-d relative action is scaled by 0.02 m / 0.05 rad and accumulated on an internal
target pose, the gripper is ±1; absolute actions are ``((x, y, z), (ex, ey, ez), (g,))`` or a dict
``{"type": "abs"|"rel", "action": array}``. Control runs at 30 Hz over 240 Hz physics (8 substeps).
Deviations: our own primitive geometry (not CALVIN's meshes), standard Panda fingers with added
fingertips (TCP 0.14 m below the flange as in ``panda_longer_finger``), no tactile or depth cameras,
the switch slides sideways on the desk instead of up a post, and the button bug of the pinned
calvin_env (docs/calvin.md §3.9) is off by default here (``button_bug=True`` turns it on; the evaluation env
turns it on by default to match calvin_env).
"""

# size: one class, calvin_env's PlayTableSimEnv surface (reset/step/get_obs/get_info/render) on one
# pybullet client; every scene number already lives in sim/scene.py and the oracle in sim/tasks.py.
from __future__ import annotations

import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as pb
import pybullet_data
from pybullet_utils import bullet_client

from gevrm_cli.sim import scene as sc

log = logging.getLogger(__name__)

MAX_REL_POS = 0.02  # m per unit relative action (docs/calvin.md §1.2)
MAX_REL_ORN = 0.05  # rad per unit relative action
ACTION_REPEAT = 8  # 240 Hz physics / 30 Hz control (docs/calvin.md §3.8)
ARM_JOINTS = list(range(7))
FINGER_JOINTS = (9, 11)
TCP_LINK = 15
CAM_LINK = 14
PANDA_LL = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_UL = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
REST_POSE = [*sc.DEFAULT_ROBOT_OBS[7:14], 0.04, 0.04]
# docs/calvin.md §3.5: static camera pose and lens (ours looks at the same desk centre).
STATIC_EYE = (2.871459009488717, -2.166602199425597, 2.555159848480571)
STATIC_TARGET = (-0.026242351159453392, -0.0302329882979393, 0.3920000493526459)
STATIC_UP = (0.4041403970338857, 0.22629790978217404, 0.8862616969685161)
STATIC_FOV = 12.0  # CALVIN uses 10; our desk is a little wider
LIGHT_ON = {"lightbulb": (1.0, 1.0, 0.0, 1.0), "led": (0.0, 1.0, 0.0, 1.0)}
LIGHT_OFF = (1.0, 1.0, 1.0, 1.0)


class TabletopEnv:
    """CALVIN-like env; see the module docstring for layout, observations and actions.

    Args:
        scene: "A", "B", "C" or "D".
        static_size: side of the square static-camera image (CALVIN: 200); 0 disables it.
        gripper_size: side of the wrist-camera image (CALVIN: 84); 0 disables it.
        renderer: "tiny" (CPU TinyRenderer, default) or "egl" (pybullet's EGL plugin, falls back to tiny).
        seed: seeds the random block placement used by ``reset()`` without ``scene_obs``.
        button_bug: replicate the pinned calvin_env's button logic (docs/calvin.md §3.9).
        detailed_robot: draw the Panda with its detailed visual meshes (about 3x slower to render).
    """

    def __init__(
        self,
        scene: str = "D",
        static_size: int = 200,
        gripper_size: int = 84,
        renderer: str = "tiny",
        seed: int = 0,
        button_bug: bool = False,
        detailed_robot: bool = False,
    ) -> None:
        if renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer={renderer!r}: expected 'tiny' or 'egl'")
        if static_size < 0 or gripper_size < 0:
            raise ValueError("static_size/gripper_size must be >= 0")
        self.layout = sc.get_layout(scene)
        self.scene = self.layout.name
        self.static_size, self.gripper_size = int(static_size), int(gripper_size)
        self.button_bug = button_bug
        self.detailed_robot = detailed_robot
        self.rng = np.random.default_rng(seed)
        self.p = _connect_direct()
        self._renderer = pb.ER_TINY_RENDERER
        if renderer == "egl":
            self._renderer = self._load_egl()
        self._tmp = tempfile.TemporaryDirectory(prefix="gevrm_sim_")
        self._build()

    @property
    def renderer(self) -> str:
        """What actually renders: ``egl``, or ``tiny`` (also when ``egl`` was asked for and its plugin
        did not load)."""
        return "tiny" if self._renderer == pb.ER_TINY_RENDERER else "egl"

    # ------------------------------------------------------------------ construction

    def _load_egl(self) -> int:
        try:
            import pkgutil

            egl = pkgutil.get_loader("eglRenderer")
            plugin = self.p.loadPlugin(egl.get_filename(), "_eglRendererPlugin") if egl else -1
        except Exception:  # pragma: no cover - depends on the machine's GL stack
            plugin = -1
        if plugin < 0:
            log.warning("EGL renderer plugin unavailable; using TinyRenderer")
            return pb.ER_TINY_RENDERER
        return pb.ER_BULLET_HARDWARE_OPENGL

    def _build(self) -> None:
        p, lay, tmp = self.p, self.layout, Path(self._tmp.name)
        p.setAdditionalSearchPath(pybullet_data.getDataPath())
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        p.setTimeStep(1.0 / 240.0)
        p.setGravity(0, 0, -9.8)
        # collision-only floor: pybullet's textured plane.urdf costs ~13 ms per TinyRenderer frame
        # (a body without a visual shape would be drawn from its collision shape, so give it a speck)
        floor = p.createCollisionShape(pb.GEOM_PLANE)
        speck = p.createVisualShape(pb.GEOM_SPHERE, radius=1e-4, visualFramePosition=(0, 0, -1))
        p.createMultiBody(0, floor, speck, (0, 0, 0))
        (tmp / "table.urdf").write_text(sc.table_urdf(lay))
        (tmp / "panda.urdf").write_text(sc.panda_urdf(pybullet_data.getDataPath(), self.detailed_robot))
        self.table = p.loadURDF(str(tmp / "table.urdf"), useFixedBase=True)
        cv2.imwrite(str(tmp / "desk.png"), cv2.cvtColor(sc.table_texture(lay), cv2.COLOR_RGB2BGR))
        tex = p.loadTexture(str(tmp / "desk.png"))
        p.changeVisualShape(self.table, -1, textureUniqueId=tex)
        self.desk_texture = tex
        self.table_links = {"base_link": -1}
        self.table_joints: dict[str, int] = {}
        for j in range(p.getNumJoints(self.table)):
            info = p.getJointInfo(self.table, j)
            self.table_links[info[12].decode()] = j
            self.table_joints[info[1].decode()] = j
        self.robot = p.loadURDF(
            str(tmp / "panda.urdf"),
            sc.ROBOT_BASE,
            useFixedBase=True,
            flags=pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
        )
        names = [p.getJointInfo(self.robot, j)[12].decode() for j in range(p.getNumJoints(self.robot))]
        if names.index("tcp") != TCP_LINK or names.index("gripper_cam") != CAM_LINK:
            raise RuntimeError(f"unexpected Panda link order: {names}")
        ped = p.createVisualShape(pb.GEOM_CYLINDER, radius=0.1, length=0.24, rgbaColor=(0.95, 0.95, 0.95, 1))
        p.createMultiBody(0, -1, ped, (sc.ROBOT_BASE[0], sc.ROBOT_BASE[1], 0.12))
        c = p.createConstraint(self.robot, 9, self.robot, 11, pb.JOINT_GEAR, (1, 0, 0), (0, 0, 0), (0, 0, 0))
        p.changeConstraint(c, gearRatio=-1, erp=0.1, maxForce=50)
        self.blocks: dict[str, int] = {}
        for name in sc.BLOCKS:
            half = [d / 2 for d in lay.block_dims(name)]
            col = p.createCollisionShape(pb.GEOM_BOX, halfExtents=half)
            vis = p.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=sc.BLOCK_RGBA[name])
            uid = p.createMultiBody(1.0, col, vis, (0, 0, 1))
            p.changeDynamics(uid, -1, lateralFriction=0.7, spinningFriction=0.001)
            self.blocks[name] = uid
        for j in (
            self.table_joints["base__slide"],
            self.table_joints["base__drawer"],
            self.table_joints["base__switch"],
        ):
            p.setJointMotorControl2(self.table, j, pb.VELOCITY_CONTROL, targetVelocity=0, force=4)
        p.setJointMotorControl2(
            self.table, self.table_joints["base__button"], pb.POSITION_CONTROL, 0, force=4
        )
        self._view = p.computeViewMatrix(STATIC_EYE, STATIC_TARGET, STATIC_UP)
        self._proj = p.computeProjectionMatrixFOV(STATIC_FOV, 1.0, 0.01, 10.0)
        self._grip_proj = p.computeProjectionMatrixFOV(75, 1.0, 0.01, 2.0)
        # extra getCameraImage lighting arguments (sim.scene_perturb); empty = pybullet's default light
        self.light: dict[str, Any] = {}
        self.target_pos = np.zeros(3)
        self.target_orn = np.zeros(3)
        self.gripper_action = 1.0
        self.lights = {"lightbulb": 0, "led": 0}
        self.button_state = 0
        self._button_pressed = False

    # ------------------------------------------------------------------ reset

    def reset(
        self, robot_obs: np.ndarray | None = None, scene_obs: np.ndarray | None = None
    ) -> dict[str, Any]:
        """Reset scene then robot (CALVIN order) and return ``get_obs()``.

        ``scene_obs`` None: doors closed, lights off, blocks placed at random (non-touching) on the desk
        and shelves with ``self.rng``. ``robot_obs`` None: CALVIN's fixed evaluation pose
        (docs/calvin.md §2.4).
        The result depends on the arguments only, never on what ran before (see ``_clear_history``).
        """
        self._clear_history()
        self._reset_scene(scene_obs)
        self._reset_robot(sc.DEFAULT_ROBOT_OBS if robot_obs is None else np.asarray(robot_obs, dtype=float))
        self.p.stepSimulation()
        # refresh contacts at the settled poses: a block resting exactly on a surface can report none
        # after a single step, and the oracle needs the start contacts (docs/calvin.md §2.5)
        self.p.performCollisionDetection()
        self._update_scene()
        return self.get_obs()

    def _clear_history(self) -> None:
        """Drop the contacts an earlier episode left cached: their impulses warm-start the solver, so a
        reset to the same state would otherwise step differently (paired evaluation arms, --workers).
        Moving the robot and the blocks out of reach of each other and the desk releases every pair."""
        p = self.p
        base = p.getBasePositionAndOrientation(self.robot)
        for k, uid in enumerate([self.robot, *self.blocks.values()]):
            p.resetBasePositionAndOrientation(uid, (10.0 + 5 * k, 10.0, 10.0), (0, 0, 0, 1))
        p.performCollisionDetection()
        p.resetBasePositionAndOrientation(self.robot, *base)

    def _reset_scene(self, scene_obs: np.ndarray | None) -> None:
        p, tj = self.p, self.table_joints
        if scene_obs is None:
            scene_obs = self.random_scene_obs()
        scene_obs = np.asarray(scene_obs, dtype=float)
        if scene_obs.shape != (24,):
            raise ValueError(f"scene_obs must have shape (24,), got {scene_obs.shape}")
        for k, name in enumerate(("base__slide", "base__drawer", "base__button", "base__switch")):
            p.resetJointState(self.table, tj[name], scene_obs[k])
        for k, name in ((4, "lightbulb"), (5, "led")):
            if scene_obs[k] not in (0.0, 1.0):
                raise ValueError(f"scene_obs[{k}] ({name}) must be 0 or 1, got {scene_obs[k]}")
            self._set_light(name, int(scene_obs[k]))
        # pinned calvin_env resets the button's logical state to OFF (docs/calvin.md §3.9)
        self.button_state = 0 if self.button_bug else self.lights["led"]
        self._button_pressed = scene_obs[2] > sc.BUTTON_RANGE / 2
        for i, name in enumerate(sc.BLOCKS):
            pos = scene_obs[6 + 6 * i : 9 + 6 * i]
            orn = p.getQuaternionFromEuler(scene_obs[9 + 6 * i : 12 + 6 * i])
            p.resetBasePositionAndOrientation(self.blocks[name], pos, orn)
            p.resetBaseVelocity(self.blocks[name], (0, 0, 0), (0, 0, 0))

    def random_scene_obs(self) -> np.ndarray:
        """A random start state: random doors/lights and blocks on non-overlapping slots (uses self.rng)."""
        rng, lay = self.rng, self.layout
        s = np.zeros(24)
        s[0] = rng.choice([0.0, sc.SLIDER_LEFT_VALUE])
        s[1] = rng.choice([0.0, sc.DRAWER_OPEN_VALUE])
        bulb = int(rng.integers(2))
        s[3], s[4], s[5] = (sc.SWITCH_ON_VALUE if bulb else 0.0), bulb, int(rng.integers(2))
        hidden = "right" if s[0] == 0.0 else "left"
        free_side = "left" if hidden == "right" else "right"
        placed: list[np.ndarray] = []
        (x0, y0), (x1, y1) = lay.table_area
        for i in range(len(sc.BLOCKS)):
            for _ in range(1000):
                u = rng.random()
                if u < 0.7:
                    xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                    z = sc.TABLE_Z + 0.02 - 1e-5
                else:
                    side = free_side if u < 0.85 else hidden
                    sx, sy, _ = lay.slider_pos(side)
                    xy = np.array([sx + rng.uniform(-0.03, 0.03), sy + rng.uniform(-0.02, 0.02)])
                    z = sc.PLANK_Z + 0.02 - 1e-5
                far_button = np.hypot(xy[0] - lay.button_x, xy[1] - sc.BUTTON_Y) > 0.09
                if far_button and all(np.hypot(*(xy - q[:2])) > 0.1 for q in placed):
                    break
            placed.append(np.array([xy[0], xy[1], z]))
            s[6 + 6 * i : 9 + 6 * i] = placed[-1]
            s[11 + 6 * i] = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
        return s

    def _reset_robot(self, robot_obs: np.ndarray) -> None:
        p = self.p
        if robot_obs.shape != (15,):
            raise ValueError(f"robot_obs must have shape (15,), got {robot_obs.shape}")
        for j, q in zip(ARM_JOINTS, robot_obs[7:14]):
            p.resetJointState(self.robot, j, q)
            p.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL, q, force=200, maxVelocity=2)
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, robot_obs[6] / 2)
        self._gripper(robot_obs[14] if robot_obs[14] in (-1.0, 1.0) else 1.0)
        pos, orn = self._tcp()
        self.target_pos, self.target_orn = pos.copy(), orn.copy()

    # ------------------------------------------------------------------ stepping

    def step(self, action: Any) -> tuple[dict[str, Any], int, bool, dict[str, Any]]:
        """Apply one CALVIN action for 8 physics steps; return ``(obs, 0, False, info)`` like calvin_env."""
        pos, orn, g = self._parse_action(action)
        self.target_pos, self.target_orn = pos, orn
        self._apply(pos, orn, g)
        for _ in range(ACTION_REPEAT):
            self.p.stepSimulation()
        # refresh contacts at the settled poses: a block resting exactly on a surface can report none
        # after a single step, and the oracle needs the start contacts (docs/calvin.md §2.5)
        self.p.performCollisionDetection()
        self._update_scene()
        return self.get_obs(), 0, False, self.get_info()

    def _parse_action(self, action: Any) -> tuple[np.ndarray, np.ndarray, float]:
        kind = "rel"
        if isinstance(action, dict):
            kind = {"abs": "abs", "cartesian_abs": "abs", "rel": "rel", "cartesian_rel": "rel"}.get(
                action.get("type")
            )
            if kind is None:
                raise ValueError(f"action type {action.get('type')!r}: expected 'abs' or 'rel'")
            action = action["action"]
        if isinstance(action, tuple) and len(action) == 3 and not np.isscalar(action[0]):
            kind = "abs"
            pos, orn, g = (np.asarray(a, dtype=float).reshape(-1) for a in action)
            if orn.shape == (4,):
                orn = np.array(self.p.getEulerFromQuaternion(orn))
            return pos.copy(), orn.copy(), _binarize(g[0])
        a = np.array(action, dtype=float).reshape(-1)  # a copy: docs/calvin.md §3.9 (in-place scaling)
        if kind == "abs":
            if a.shape == (8,):
                return a[:3], np.array(self.p.getEulerFromQuaternion(a[3:7])), _binarize(a[7])
            if a.shape != (7,):
                raise ValueError(f"absolute action must have 7 or 8 values, got {a.shape}")
            return a[:3], a[3:6], _binarize(a[6])
        if a.shape != (7,):
            raise ValueError(f"relative action must have 7 values, got {a.shape}")
        return self.target_pos + a[:3] * MAX_REL_POS, self.target_orn + a[3:6] * MAX_REL_ORN, _binarize(a[6])

    def _apply(self, pos: np.ndarray, orn: np.ndarray, g: float) -> None:
        p = self.p
        quat = p.getQuaternionFromEuler(orn)
        q = p.calculateInverseKinematics(
            self.robot, TCP_LINK, pos, quat, lowerLimits=[-7] * 9, upperLimits=[7] * 9, jointRanges=[7] * 9,
            restPoses=REST_POSE,
        )  # fmt: skip
        q = np.clip(np.asarray(q[:7]), PANDA_LL, PANDA_UL)
        for j in ARM_JOINTS:
            p.setJointMotorControl2(self.robot, j, pb.POSITION_CONTROL, q[j], force=200, maxVelocity=2)
        self._gripper(g)

    def _gripper(self, g: float) -> None:
        self.gripper_action = float(g)
        target, force = (0.04, 2.0) if g > 0 else (0.0, 200.0)
        for j in FINGER_JOINTS:
            self.p.setJointMotorControl2(
                self.robot, j, pb.POSITION_CONTROL, target, force=force, maxVelocity=1
            )

    def _update_scene(self) -> None:
        """Button edge trigger toggles the LED; switch level sets the bulb (docs/calvin.md §3.7)."""
        b = self.joint_value("base__button")
        pressed = b > sc.BUTTON_RANGE / 2
        if pressed and not self._button_pressed:
            self.button_state = 1 - self.button_state
            self._set_light("led", self.button_state)
        self._button_pressed = pressed
        bulb = int(self.joint_value("base__switch") > sc.SWITCH_RANGE / 2)
        if bulb != self.lights["lightbulb"]:
            self._set_light("lightbulb", bulb)

    def _set_light(self, name: str, state: int) -> None:
        self.lights[name] = int(state)
        link = self.table_links["led_link" if name == "led" else "light_link"]
        self.p.changeVisualShape(self.table, link, rgbaColor=LIGHT_ON[name] if state else LIGHT_OFF)

    # ------------------------------------------------------------------ observations

    def joint_value(self, name: str) -> float:
        return float(self.p.getJointState(self.table, self.table_joints[name])[0])

    def _tcp(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.p.getLinkState(self.robot, TCP_LINK, computeForwardKinematics=True)
        return np.array(st[4]), np.array(self.p.getEulerFromQuaternion(st[5]))

    def get_robot_obs(self) -> np.ndarray:
        pos, orn = self._tcp()
        joints = [s[0] for s in self.p.getJointStates(self.robot, [*ARM_JOINTS, *FINGER_JOINTS])]
        width = joints[7] + joints[8]
        return np.array([*pos, *orn, width, *joints[:7], self.gripper_action], dtype=np.float64)

    def get_scene_obs(self) -> np.ndarray:
        vals = [self.joint_value(n) for n in ("base__slide", "base__drawer", "base__button", "base__switch")]
        vals += [self.lights["lightbulb"], self.lights["led"]]
        for name in sc.BLOCKS:
            pos, orn = self.p.getBasePositionAndOrientation(self.blocks[name])
            vals += [*pos, *self.p.getEulerFromQuaternion(orn)]
        return np.array(vals, dtype=np.float64)

    def get_state_obs(self) -> dict[str, np.ndarray]:
        return {"robot_obs": self.get_robot_obs(), "scene_obs": self.get_scene_obs()}

    def render_static(self, size: int | None = None) -> np.ndarray:
        s = size or self.static_size or 200
        img = self.p.getCameraImage(
            s, s, self._view, self._proj, renderer=self._renderer, flags=pb.ER_NO_SEGMENTATION_MASK, shadow=0,
            **self.light,
        )[2]  # fmt: skip
        return np.asarray(img, dtype=np.uint8).reshape(s, s, 4)[:, :, :3].copy()

    def render_gripper(self, size: int | None = None) -> np.ndarray:
        s = size or self.gripper_size or 84
        st = self.p.getLinkState(self.robot, CAM_LINK, computeForwardKinematics=True)
        pos = np.array(st[4])
        rot = np.array(self.p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        # docs/calvin.md §3.5: eye at the link, target pos + R[:,1], up -R[:,2]
        view = self.p.computeViewMatrix(pos, pos + rot[:, 1], -rot[:, 2])
        img = self.p.getCameraImage(
            s, s, view, self._grip_proj, renderer=self._renderer, flags=pb.ER_NO_SEGMENTATION_MASK, shadow=0,
            **self.light,
        )[2]  # fmt: skip
        return np.asarray(img, dtype=np.uint8).reshape(s, s, 4)[:, :, :3].copy()

    def get_obs(self) -> dict[str, Any]:
        """CALVIN's obs dict: ``rgb_obs`` (cameras with size > 0), ``robot_obs`` (15,), ``scene_obs`` (24,)."""
        rgb: dict[str, np.ndarray] = {}
        if self.static_size:
            rgb["rgb_static"] = self.render_static()
        if self.gripper_size:
            rgb["rgb_gripper"] = self.render_gripper()
        return {"rgb_obs": rgb, "robot_obs": self.get_robot_obs(), "scene_obs": self.get_scene_obs()}

    def render(self, mode: str = "rgb_array") -> np.ndarray:
        return self.render_static()

    def get_info(self) -> dict[str, Any]:
        """CALVIN's info dict (docs/calvin.md §3.4): robot_info and scene_info, pybullet contact tuples."""
        p = self.p
        pos, orn = self._tcp()
        robot = self.get_robot_obs()
        movable = {}
        for name, uid in self.blocks.items():
            bpos, born = p.getBasePositionAndOrientation(uid)
            lin, ang = p.getBaseVelocity(uid)
            movable[name] = {
                "current_pos": np.array(bpos),
                "current_orn": np.array(born),
                "current_lin_vel": np.array(lin),
                "current_ang_vel": np.array(ang),
                "contacts": p.getContactPoints(bodyA=uid),
                "uid": uid,
            }
        return {
            "robot_info": {
                "tcp_pos": pos,
                "tcp_orn": orn,
                "gripper_opening_width": float(robot[6]),
                "arm_joint_states": list(robot[7:14]),
                "gripper_action": self.gripper_action,
                "uid": self.robot,
                "contacts": p.getContactPoints(bodyA=self.robot),
            },
            "scene_info": {
                "fixed_objects": {
                    "table": {
                        "uid": self.table,
                        "links": dict(self.table_links),
                        "contacts": p.getContactPoints(bodyA=self.table),
                    }
                },
                "movable_objects": movable,
                "doors": {n: {"current_state": self.joint_value(n)} for n in ("base__slide", "base__drawer")},
                "buttons": {
                    "base__button": {
                        "joint_state": self.joint_value("base__button"),
                        "logical_state": self.button_state,
                    }
                },
                "switches": {
                    "base__switch": {
                        "joint_state": self.joint_value("base__switch"),
                        "logical_state": self.lights["lightbulb"],
                    }
                },
                "lights": {n: {"logical_state": self.lights[n]} for n in ("lightbulb", "led")},
            },
        }

    def close(self) -> None:
        """Disconnect from pybullet and delete the generated URDFs."""
        if getattr(self, "p", None) is not None:
            try:
                self.p.disconnect()
            except Exception:  # already disconnected
                pass
            self.p = None
        if getattr(self, "_tmp", None) is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> TabletopEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def _connect_direct() -> bullet_client.BulletClient:
    """A DIRECT pybullet client, keeping stdout clean: connecting with options prints "argv[0]=" on
    file descriptor 1, which would corrupt ``--json`` output of the commands that build an env."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        return bullet_client.BulletClient(connection_mode=pb.DIRECT)
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _binarize(g: float) -> float:
    """Every CALVIN wrapper binarises the gripper as ``1 if g > 0 else -1`` (docs/calvin.md §3.3)."""
    return 1.0 if float(g) > 0 else -1.0
