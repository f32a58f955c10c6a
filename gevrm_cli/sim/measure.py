"""Expert success rates per task and scene: how good the scripted demonstrations are.

For every (scene, task) it draws CALVIN initial conditions (docs/calvin.md §2.2) that satisfy the
task's symbolic precondition (docs/calvin.md §2.3), prepares what a condition cannot express (a block
held in the gripper, a block in the drawer, a stack), runs `ScriptedExpert` for at most ``EP_LEN`` = 360
steps and counts a success when the oracle fires, exactly as the CALVIN protocol judges a subtask.

    python -m gevrm_cli.sim.measure --trials 5 --scenes A,B,C,D
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator

import numpy as np

from gevrm_cli.progress import Progress, ensure
from gevrm_cli.sim import scene as sc
from gevrm_cli.sim.env import TabletopEnv
from gevrm_cli.sim.expert import ScriptedExpert
from gevrm_cli.sim.tasks import Tasks
from gevrm_cli.task_table import TASK_NAMES

EP_LEN = 360


def _color(task: str) -> str:
    return task.split("_")[1]


def _requirement(task: str, cond: dict) -> bool:
    """Whether a CALVIN initial condition allows ``task`` directly or after our preparation."""
    if task.startswith(("rotate_", "push_")) and task != "push_into_drawer":
        return cond[f"{_color(task)}_block"] == "table"
    if task == "move_slider_left":
        return cond["slider"] == "right"
    if task == "move_slider_right":
        return cond["slider"] == "left"
    if task == "open_drawer":
        return cond["drawer"] == "closed"
    if task == "close_drawer":
        return cond["drawer"] == "open"
    if task.startswith("lift_") and task.endswith("_table"):
        return cond[f"{_color(task)}_block"] == "table"
    if task.startswith("lift_") and task.endswith("_slider"):
        where = cond[f"{_color(task)}_block"]
        return (where, cond["slider"]) in (("slider_left", "right"), ("slider_right", "left"))
    if task.startswith("lift_") and task.endswith("_drawer"):
        return cond["drawer"] == "open" and cond[f"{_color(task)}_block"] == "table"
    if task == "place_in_slider":
        return any(cond[f"{c}_block"] == "table" for c in ("red", "blue", "pink"))
    if task == "place_in_drawer":
        return cond["drawer"] == "open" and any(
            cond[f"{c}_block"] == "table" for c in ("red", "blue", "pink")
        )
    if task in ("stack_block", "unstack_block"):
        return [cond[f"{c}_block"] for c in ("red", "blue", "pink")].count("table") == 2
    if task == "push_into_drawer":
        return (
            cond["drawer"] == "open"
            and [cond[f"{c}_block"] for c in ("red", "blue", "pink")].count("table") == 1
        )
    light, want = ("lightbulb" if "lightbulb" in task else "led"), (0 if "_on_" in task else 1)
    return cond[light] == want


def run_expert(
    env: TabletopEnv, expert: ScriptedExpert, task: str, max_steps: int = EP_LEN
) -> tuple[bool, int]:
    """Run the expert on ``task`` from the current state; (success, steps) as the protocol judges it."""
    oracle = Tasks()
    expert.reset(task)
    start = env.get_info()
    for t in range(max_steps):
        _, _, _, info = env.step(expert.act(None))
        if oracle.get_task_info_for_set(start, info, {task}):
            return True, t + 1
    return False, max_steps


def prepare(env: TabletopEnv, task: str, rng: np.random.Generator) -> bool:
    """Reset ``env`` to a random CALVIN initial condition fit for ``task`` and set up the rest.

    Returns False when the preparation itself failed (e.g. the preparatory grasp slipped).
    """
    conds = [c for c in sc.calvin_initial_states() if _requirement(task, c)]
    cond = conds[int(rng.integers(len(conds)))]
    robot_obs, scene_obs = sc.state_for_initial_condition(env.scene, cond, rng)
    table_blocks = [i for i, c in enumerate(("red", "blue", "pink")) if cond[f"{c}_block"] == "table"]
    lay = env.layout
    if task.startswith("lift_") and task.endswith("_drawer"):
        i = ("red", "blue", "pink").index(_color(task))
        y = sc.DRAWER_FACE_Y - sc.DRAWER_OPEN_VALUE + 0.11
        scene_obs[6 + 6 * i : 9 + 6 * i] = (
            lay.drawer_x + rng.uniform(-0.04, 0.04),
            y,
            sc.DRAWER_FLOOR_Z + 0.02 - 1e-5,
        )
    if task == "unstack_block":
        bottom, top = table_blocks[0], table_blocks[1]
        if rng.random() < 0.5:
            bottom, top = top, bottom
        scene_obs[6 + 6 * top : 9 + 6 * top] = scene_obs[6 + 6 * bottom : 9 + 6 * bottom] + np.array(
            [0, 0, 0.04]
        )
    env.reset(robot_obs, scene_obs)
    expert = ScriptedExpert(env)
    if task in ("place_in_slider", "place_in_drawer", "stack_block"):
        i = int(rng.choice(table_blocks))
        ok, _ = run_expert(env, expert, f"lift_{('red', 'blue', 'pink')[i]}_block_table")
        return ok
    if task == "unstack_block":
        for _ in range(30):  # let the stack settle
            env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    return True


def measure_success(
    scenes: tuple[str, ...] = sc.SCENES,
    tasks: tuple[str, ...] = TASK_NAMES,
    trials: int = 5,
    seed: int = 0,
    progress: Progress | None = None,
) -> dict[str, dict[str, float]]:
    """``{scene: {task: success rate}}`` of the scripted expert (physics only, no rendering)."""
    progress = ensure(progress)
    progress.start(len(scenes) * len(tasks) * trials, "expert success")
    result: dict[str, dict[str, float]] = {}
    for scene in scenes:
        env = TabletopEnv(scene, static_size=0, gripper_size=0, seed=seed)
        rng = np.random.default_rng([seed, ord(scene)])
        result[scene] = {}
        for task in tasks:
            wins = 0
            for _ in range(trials):
                ready = prepare(env, task, rng)
                if ready and run_expert(env, ScriptedExpert(env), task)[0]:
                    wins += 1
                progress.advance(1)
            result[scene][task] = wins / trials
        env.close()
    return result


def _rows(result: dict[str, dict[str, float]]) -> Iterator[str]:
    scenes = list(result)
    yield "| task | " + " | ".join(scenes) + " |"
    yield "| --- |" + " ---: |" * len(scenes)
    for task in next(iter(result.values())):
        yield f"| {task} | " + " | ".join(f"{result[s][task]:.0%}" for s in scenes) + " |"
    yield "| **mean** | " + " | ".join(f"{np.mean(list(result[s].values())):.0%}" for s in scenes) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="A,B,C,D")
    ap.add_argument("--tasks", default=",".join(TASK_NAMES))
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the table as JSON here")
    args = ap.parse_args(argv)
    result = measure_success(
        tuple(args.scenes.split(",")), tuple(args.tasks.split(",")), args.trials, args.seed
    )
    for row in _rows(result):
        sys.stdout.write(row + "\n")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
