"""Deterministic stand-ins for the evaluator's env and policies (importable by spawned workers).

``FakeEnv`` obeys the EvalEnv contract of `evaluation.envs`: a subtask counts as solved once the
policy's x-actions since the subtask started sum past ``THRESHOLD``; images depend on the step count,
state vectors on the step count and the last action, so tests can see exactly what a policy was shown.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

THRESHOLD = 1.5


class FakeEnv:
    raw = None

    def __init__(self, cfg: Any = None) -> None:
        self.size = getattr(cfg, "static_size", 16) or 16
        self.t = 0
        self.progress = 0.0
        self.last = np.zeros(7)

    def reset_to(self, condition: dict[str, Any]) -> dict[str, Any]:
        self.t, self.progress, self.last = 0, 0.0, np.zeros(7)
        self.led = condition["led"]
        return self._obs()

    def _obs(self) -> dict[str, Any]:
        img = np.full((self.size, self.size, 3), (self.t * 7) % 256, dtype=np.uint8)
        img[: self.size // 2, :, 0] = 200  # some structure so geometric perturbations change pixels
        return {
            "rgb_obs": {"rgb_static": img},
            "robot_obs": np.arange(15, dtype=np.float64) + self.t,
            "scene_obs": np.concatenate([[self.led], self.last, np.zeros(16)]).astype(np.float64),
        }

    def step(self, action: np.ndarray) -> dict[str, Any]:
        self.t += 1
        self.last = np.array(action, dtype=np.float64)
        self.progress += float(action[0])
        return self._obs()

    def start_subtask(self) -> None:
        self.progress = 0.0

    def solved(self, task: str) -> bool:
        return self.progress >= THRESHOLD

    def describe(self) -> dict[str, Any]:
        return {"env": "fake", "static_size": self.size}

    def close(self) -> None:
        pass


def make_env(cfg: Any) -> FakeEnv:
    return FakeEnv(cfg)


class SlowRandomPolicy:
    """Seeded random actions, sleeping a little per step so a test can kill a run midway."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        time.sleep(0.004)
        return self.rng.uniform(-1, 1, size=7)


class ExplodingPolicy:
    """Raises on the 4th step of every chain."""

    def __init__(self) -> None:
        self.n = 0

    def seed(self, seed: int) -> None:
        self.n = 0

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        self.n += 1
        if self.n == 4:
            raise RuntimeError("boom at step 4")
        return np.zeros(7)


class RecordingPolicy:
    """Image-blind scripted actions; records every (obs, instruction) it is shown."""

    seen: list[tuple[dict[str, Any], str]] = []

    def __init__(self) -> None:
        type(self).seen = []
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        type(self).seen.append((obs, instruction))
        self.k += 1
        a = np.zeros(7)
        a[0] = 0.1 if self.k % 3 else -0.05  # deterministic small motions
        a[6] = 1.0
        return a


class CheckpointRandomPolicy(SlowRandomPolicy):
    """SlowRandomPolicy that accepts --checkpoint (and ignores it): for the weights bookkeeping."""

    def __init__(self, checkpoint: str | None = None, device: str = "cpu") -> None:
        super().__init__()
