"""Embedded CALVIN-like env: steps/s with rendering (static 200 or 128 px + gripper 84) vs physics only.

Ratios are against physics-only stepping measured in the same run; the detailed-mesh Panda row shows
what the default collision-mesh visuals save. calvin.md §6 measured the real calvin_env on a 2-core CPU
at 15.8-16.3 steps/s (TinyRenderer, 200 + 84 px) and about 350 steps/s without rendering.

    python bench/bench_sim.py --steps 100
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gevrm_cli.sim.env import TabletopEnv
from gevrm_cli.sim.scene import state_for_initial_condition

COND = {"led": 0, "lightbulb": 1, "slider": "left", "drawer": "open",
        "red_block": "table", "blue_block": "table", "pink_block": "slider_right", "grasped": 0}  # fmt: skip


def steps_per_s(steps: int, **kw) -> float:
    with TabletopEnv("D", **kw) as env:
        env.reset(*state_for_initial_condition("D", COND))
        rng = np.random.default_rng(0)
        actions = np.concatenate([rng.uniform(-0.3, 0.3, (steps, 6)), np.ones((steps, 1))], axis=1)
        env.step(actions[0])  # warm-up
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    base = steps_per_s(args.steps * 4, static_size=0, gripper_size=0)
    rows = [
        ("physics only", base),
        ("static 200 + gripper 84", steps_per_s(args.steps, static_size=200, gripper_size=84)),
        ("static 128 + gripper 84", steps_per_s(args.steps, static_size=128, gripper_size=84)),
        ("static 200 only", steps_per_s(args.steps, static_size=200, gripper_size=0)),
        ("static 200 + 84, detailed Panda", steps_per_s(args.steps, static_size=200, gripper_size=84, detailed_robot=True)),
    ]  # fmt: skip
    print(f"TinyRenderer, scene D, {args.steps} steps per row")
    for name, sps in rows:
        print(f"{name:34s} {sps:8.1f} steps/s   {sps / base:6.3f}x physics-only")


if __name__ == "__main__":
    main()
