"""``--env builtin``: gevrm's pybullet mimic of CALVIN's tabletop as an EvalEnv.

`sim.env.TabletopEnv` steps and renders, `sim.tasks.Tasks` (CALVIN's oracle logic) judges, and
`sim.scene` turns CALVIN's initial conditions into start states, seeded as CALVIN seeds them.

    env = BuiltinEvalEnv(scene="D", static_size=200)
    obs = env.reset_to(condition); env.start_subtask(); obs = env.step(action); env.solved("open_drawer")
"""

from __future__ import annotations

from typing import Any

import numpy as np


class BuiltinEvalEnv:
    """`sim.env.TabletopEnv` + `sim.tasks.Tasks` oracle + `sim.scene` initial conditions."""

    def __init__(
        self,
        scene: str = "D",
        static_size: int = 200,
        gripper_size: int = 84,
        renderer: str = "tiny",
        seed: int = 0,
        button_bug: bool = False,
    ) -> None:
        from gevrm_cli.sim.env import TabletopEnv
        from gevrm_cli.sim.tasks import Tasks

        self.scene = scene
        self.raw = TabletopEnv(
            scene=scene,
            static_size=static_size,
            gripper_size=gripper_size,
            renderer=renderer,
            seed=seed,
            button_bug=button_bug,
        )
        self.oracle = Tasks()
        self.renderer = self.raw.renderer  # what actually renders: egl falls back to tiny without its plugin
        self.render_fingerprint = self._fingerprint()
        self._start_info: dict[str, Any] | None = None
        self._info: dict[str, Any] | None = None

    def _fingerprint(self) -> dict[str, Any]:
        """Hash and mean colour of a fixed reference frame (chain 0's start, 64 px), so a result shows
        when the pixels differ from another run's (renderer, GL stack, scene textures;
        docs/evaluation.md §2.3)."""
        import hashlib

        from gevrm_cli.evaluation.sequences import get_sequences

        self.reset_to(get_sequences()[0][0])
        img = self.raw.render_static(size=64)
        return {
            "frame": "chain 0 start, static camera, 64x64",
            "sha256": hashlib.sha256(img.tobytes()).hexdigest()[:16],
            "mean_rgb": [round(float(v), 3) for v in img.reshape(-1, 3).mean(axis=0)],
        }

    def reset_to(self, condition: dict[str, Any], edit: Any = None) -> dict[str, Any]:
        """Reset to CALVIN's start state of ``condition``; ``edit(robot_obs, scene_obs)`` may change it
        first (the robot-init and object-swap axes)."""
        from gevrm_cli.sim.scene import state_for_initial_condition

        # rng=None: CALVIN's own FNV-1 seeding of the block slots and yaws (docs/calvin.md §2.4).
        robot_obs, scene_obs = state_for_initial_condition(self.scene, condition, None)
        if edit is not None:
            robot_obs, scene_obs = edit(robot_obs, scene_obs)
        obs = self.raw.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        self._info = None
        return obs

    def step(self, action: np.ndarray) -> dict[str, Any]:
        obs, _, _, info = self.raw.step(action)
        self._info = info
        return obs

    def start_subtask(self) -> None:
        self._start_info = self.raw.get_info() if self._info is None else self._info

    def solved(self, task: str) -> bool:
        if self._start_info is None or self._info is None:
            return False
        return bool(self.oracle.get_task_info_for_set(self._start_info, self._info, {task}))

    def describe(self) -> dict[str, Any]:
        import importlib.metadata

        import pybullet

        return {
            "env": "builtin",
            "env_class": "gevrm_cli.sim.env.TabletopEnv",
            "scene": self.scene,
            "renderer": self.renderer,
            "static_size": self.raw.static_size,
            "gripper_size": self.raw.gripper_size,
            "button_bug": self.raw.button_bug,
            "render_fingerprint": self.render_fingerprint,
            "pybullet": importlib.metadata.version("pybullet"),
            "pybullet_api_version": getattr(pybullet, "getAPIVersion", lambda: None)(),
        }

    def close(self) -> None:
        self.raw.close()
