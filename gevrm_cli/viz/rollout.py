"""Stream closed-loop rollouts (`gevrm eval --rerun`) to rerun as they happen.

    logger = RolloutLogger(rec)
    logger.start_chain(0, ["open_drawer", "push_red_block_left", ...], arm="noise")
    logger.log_step(step, obs_perturbed, obs_clean, goal_frame, action)   # every env step
    logger.log_subtask("open_drawer", success=True)

Entities: ``rollout/obs/perturbed`` (what the policy sees), ``rollout/obs/clean``, ``rollout/goal``
(the planner's goal frame, when there is one), ``rollout/action`` (7 lines), ``rollout/instruction``,
``rollout/completed`` and ``rollout/events``. Fixed paths keep one live layout for every chain; the
``step`` timeline counts env steps over the whole evaluation (so chains follow each other instead of
overwriting), ``chain_step`` restarts per chain and ``chain`` is the chain index.
Frames are JPEG (docs/ecosystem.md §2.4: live rollouts → JPEG) and logged every ``every`` steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gevrm_cli.viz.dataset import DIM_NAMES
from gevrm_cli.viz.png import encode_jpeg


def _rgb(obs: Any, camera: str) -> np.ndarray | None:
    """The camera image of an env observation dict, or the array itself."""
    if obs is None:
        return None
    if isinstance(obs, dict):
        obs = obs.get("rgb_obs", obs).get(camera)
    if obs is None:
        return None
    a = np.asarray(obs)
    if hasattr(obs, "detach"):  # torch tensor
        a = obs.detach().cpu().numpy()
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = a.transpose(1, 2, 0)  # CHW → HWC
    if a.dtype != np.uint8:
        a = np.clip(a * 255.0 if a.max() <= 1.0 else a, 0, 255).astype(np.uint8)
    return a


class RolloutLogger:
    """Logs one evaluation's chains to a rerun ``RecordingStream`` (see module docstring)."""

    def __init__(self, rec: Any, camera: str = "rgb_static", every: int = 1, jpeg_quality: int = 80) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        import rerun as rr

        self.rr, self.rec = rr, rec
        self.camera, self.every, self.quality = camera, int(every), int(jpeg_quality)
        self.chain = -1
        self.arm = ""
        self.instructions: list[str] = []
        self.completed = 0
        self.step = 0  # within the chain
        self.offset = 0  # global steps before this chain
        self.subtask = 0
        rec.log("rollout/action", rr.SeriesLines(names=DIM_NAMES["rel_actions"]), static=True)

    def _root(self) -> str:
        return "rollout"

    def _time(self) -> None:
        self.rec.set_time("chain", sequence=max(self.chain, 0))
        self.rec.set_time("chain_step", sequence=self.step)
        self.rec.set_time("step", sequence=self.offset + self.step)

    def start_chain(self, index: int, instructions: Sequence[str], arm: str = "") -> None:
        """Begin chain ``index`` with its (up to five) subtask instructions."""
        rr = self.rr
        if self.chain >= 0:
            self.offset += self.step + 1
        self.chain, self.arm, self.instructions = int(index), arm, list(instructions)
        self.completed, self.step, self.subtask = 0, 0, 0
        root = self._root()
        self._time()
        self.rec.log(f"{root}/completed", rr.Scalars(0.0))
        self._instruction()
        where = f" ({arm})" if arm else ""
        self.rec.log(
            f"{root}/events", rr.TextLog(f"chain {index}{where} start: {' → '.join(self.instructions)}")
        )

    def _instruction(self) -> None:
        lines = [
            f"{'▶ ' if i == self.subtask else ('✓ ' if i < self.subtask else '  ')}{i + 1}. {t}"
            for i, t in enumerate(self.instructions)
        ]
        self.rec.log(f"{self._root()}/instruction", self.rr.TextDocument("\n".join(lines)))

    def log_step(
        self,
        step: int | None,
        obs_perturbed: Any,
        obs_clean: Any = None,
        goal_frame: Any = None,
        action: Any = None,
    ) -> None:
        """One env step: images every ``every`` steps, the goal frame if any, and the action.

        ``step`` is the caller's counter (e.g. within the subtask) and is only informative: the
        timelines count calls, so a counter that restarts per subtask never rewinds the plot.
        """
        rr = self.rr
        self.step += 1
        self._time()
        root = self._root()
        if self.step % self.every == 0:
            for name, obs in (("obs/perturbed", obs_perturbed), ("obs/clean", obs_clean)):
                img = _rgb(obs, self.camera)
                if img is not None:
                    self.rec.log(
                        f"{root}/{name}",
                        rr.EncodedImage(contents=encode_jpeg(img, self.quality), media_type="image/jpeg"),
                    )
            goal = _rgb(goal_frame, self.camera)
            if goal is not None:
                self.rec.log(
                    f"{root}/goal",
                    rr.EncodedImage(contents=encode_jpeg(goal, self.quality), media_type="image/jpeg"),
                )
        if action is not None:
            self.rec.log(f"{root}/action", rr.Scalars(np.asarray(action, np.float64).reshape(-1)))

    def log_subtask(self, task: str, success: bool) -> None:
        """The outcome of the current subtask; the instruction panel moves on."""
        rr = self.rr
        self._time()
        root = self._root()
        self.completed += int(bool(success))
        self.rec.log(f"{root}/completed", rr.Scalars(float(self.completed)))
        level = "INFO" if success else "WARN"
        self.rec.log(
            f"{root}/events",
            rr.TextLog(f"step {self.step}: {task} {'solved' if success else 'failed'}", level=level),
        )
        self.subtask += 1
        self._instruction()

    def end_chain(self) -> None:
        """Close the chain (the final count is already logged); resets sticky time for later static data."""
        self.rec.log(
            f"{self._root()}/events", self.rr.TextLog(f"chain {self.chain} done: {self.completed} completed")
        )
        self.rec.reset_time()


__all__ = ["RolloutLogger"]
