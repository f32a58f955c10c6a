"""Oracle goals for GEVRM's closed loop: frames of the scripted expert solving the same subtask.

``goals: oracle`` in a gevrm YAML replaces the planner by a recorded expert rollout of the subtask
from the same start state (recorded in ``bind(env, task)``, then the env is restored): the frames
the expert saw become the goals, which bounds what the goal-guided policy alone can do. A plan
starts at the policy's *progress* along that rollout (the recorded frame nearest to the current
image, never moving backwards), not at the policy's clock. It drives ``sim.expert``, so it lives
here with evaluation and not in the policy package (which knows no simulator).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from gevrm_cli.policies.gevrm.agent import static_image
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, parse_goal_select


def small_frame(img: np.ndarray) -> np.ndarray:
    """A 16x16 float copy of a frame, for the nearest-frame progress search."""
    import cv2

    return cv2.resize(img, (16, 16), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


class OracleGoals:
    """A :class:`~gevrm_cli.policies.gevrm.agent.GoalSource` replaying the scripted expert's frames."""

    kind = "oracle"
    stride = 1  # a recorded frame per control step

    def __init__(self, config: GevrmPolicyConfig) -> None:
        self.config = config
        self.frames: list[np.ndarray] | None = None
        self.small: np.ndarray | None = None
        self.progress = 0
        self._vae: Any = None  # config.oracle_vae's VAE, loaded on first use and shared by forks

    def reset(self) -> None:
        self.frames, self.small, self.progress = None, None, 0

    def fork(self) -> OracleGoals:
        other = OracleGoals(self.config)
        other._vae = self._vae
        return other

    def record(self, frames: list[np.ndarray]) -> None:
        """Use ``frames`` (the rollout, start frame first) as this subtask's demonstration."""
        self.frames = frames
        self.small = np.stack([small_frame(f) for f in frames])
        self.progress = 0

    def bind(self, env: Any, task: str) -> None:
        """Record the scripted expert solving ``task`` from the env's current state, then restore it.

        The recording ends on the frame before the step that solves the task: the last frame of the
        language window `gevrm collect` writes, so ``goal_select=final`` shows the policy its training
        goal (both come from :func:`gevrm_cli.sim.expert.expert_subtask`)."""
        from gevrm_cli.sim.expert import ScriptedExpert, expert_subtask

        start = env.get_obs()
        robot, scene = np.array(start["robot_obs"], copy=True), np.array(start["scene_obs"], copy=True)
        frames = [static_image(start).copy()]
        steps = expert_subtask(env, ScriptedExpert(env), task, start, self.config.oracle_max_steps)
        for _, _, nxt, solved in steps:
            if solved:
                break
            frames.append(static_image(nxt).copy())
        env.reset(robot_obs=robot, scene_obs=scene)
        self.record(frames)

    def view(self, perturb: Callable[[np.ndarray], np.ndarray]) -> None:
        """With ``oracle_perturbed``: the recorded frames as the perturbed camera shows them (the
        progress search then compares like with like)."""
        if self.config.oracle_perturbed and self.frames is not None:
            self.record([perturb(f.copy()) for f in self.frames])

    def plan(
        self, history: Sequence[np.ndarray], instruction: str, generator: torch.Generator
    ) -> torch.Tensor:
        if self.frames is None or self.small is None:
            raise RuntimeError("goals=oracle needs bind(env, task) before the first step")
        c = self.config
        n_future = c.goal_frames - c.condition_frames
        # progress: the nearest recorded frame at or after the last one (monotone, so a policy
        # that hovers does not jump back along the demonstration)
        d = ((self.small[self.progress :] - small_frame(history[-1])) ** 2).mean(axis=(1, 2, 3))
        self.progress += int(np.argmin(d))
        last = len(self.frames) - 1
        final = parse_goal_select(c.goal_select)[0] == "final"
        if final:
            idx = [last] * n_future
        else:
            idx = [min(self.progress + 1 + m, last) for m in range(n_future)]
        if c.oracle_vae:
            return self._through_vae(history, last if final else None, idx)
        return torch.from_numpy(np.stack([self.frames[i] for i in idx]))  # (M, H, W, 3)

    def _through_vae(self, history: Sequence[np.ndarray], final: int | None, idx: list[int]) -> torch.Tensor:
        """The plan's frames as ``oracle_vae`` decodes them: one clip of the last condition frames and
        the goal frames (with goal_select=final, frames ``oracle_vae_interval`` apart ending on the
        final one, as the planner's clip would), encoded and decoded; with ``goal_residual`` each goal
        is x_t + (x̂_goal − x̂_t)."""
        from gevrm_cli.models.planner import clip_rows, vae_roundtrip
        from gevrm_cli.policies.gevrm.factory import load_video_vae

        c, frames = self.config, self.frames
        assert frames is not None
        if self._vae is None:
            self._vae = load_video_vae(str(c.oracle_vae), device=c.device)
        hist = list(history)[-c.condition_frames :]
        cond = [hist[0]] * (c.condition_frames - len(hist)) + hist
        n_future = c.goal_frames - c.condition_frames
        future = idx if final is None else clip_rows(final, self.progress, n_future, c.oracle_vae_interval)
        clip = torch.from_numpy(np.stack(cond + [frames[i] for i in future]))[None]  # (1, T, H, W, 3)
        rec = vae_roundtrip(self._vae, clip)[0]
        goals = rec[c.condition_frames :]
        if final is not None:
            goals = goals[-1:].expand(n_future, -1, -1, -1)
        if c.goal_residual:
            now = torch.from_numpy(np.asarray(hist[-1])).int()
            goals = (now + goals.int() - rec[c.condition_frames - 1].int()).clamp(0, 255).to(torch.uint8)
        return goals.contiguous()  # (M, H, W, 3) uint8


__all__ = ["OracleGoals", "small_frame"]
