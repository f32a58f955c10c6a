"""A user perturbation and a two-camera fake env for the severity / composition tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from evaluation.evalfakes import FakeEnv

CALLS: list[tuple[Any, int]] = []


def darken(img: np.ndarray, rng: np.random.Generator, severity: int | str) -> np.ndarray:
    """Scale the image by a factor drawn from rng, stronger with severity (paper = level 3)."""
    level = 3 if severity == "paper" else int(severity)
    f = 1.0 - 0.15 * level * rng.uniform(0.5, 1.0)
    CALLS.append((severity, round(f, 6)))
    return (img.astype(np.float32) * f).astype(np.uint8)


def wrong_dtype(img: np.ndarray, rng: np.random.Generator, severity: int | str) -> np.ndarray:
    return img.astype(np.float32)


class TwoCameraEnv(FakeEnv):
    """FakeEnv with a 12 px gripper image as well."""

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        grip = np.full((12, 12, 3), 90, np.uint8)
        grip[:6] = 250
        obs["rgb_obs"]["rgb_gripper"] = grip
        return obs


def make_two_camera_env(cfg: Any) -> TwoCameraEnv:
    return TwoCameraEnv(cfg)


class RedTopPolicy:
    """Moves +x in proportion to how much of the top half of the static image is still the fake env's red.

    Clean images solve each FakeEnv subtask in 3 steps; perturbations that blacken or cover the top
    half slow it down, so success falls with severity.
    """

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        img = obs["rgb_obs"]["rgb_static"]
        frac = float((img[: img.shape[0] // 2, :, 0] == 200).mean())
        a = np.zeros(7)
        a[0] = 0.6 * frac**3
        return a
