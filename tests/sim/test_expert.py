"""Scripted experts solve their task (the oracle fires) where doing nothing does not.

All 34 tasks in scene D and one per other scene, one start state each; `python -m gevrm_cli.sim.measure`
covers all 34 x 4 with several start states.
"""

from __future__ import annotations

import numpy as np
import pytest

from gevrm_cli.sim import measure
from gevrm_cli.sim.env import TabletopEnv
from gevrm_cli.sim.expert import ScriptedExpert
from gevrm_cli.sim.play import feasible_tasks, symbolic_state
from gevrm_cli.sim.tasks import Tasks
from gevrm_cli.task_table import TASK_NAMES

# every task in the evaluation scene D, plus one task in each training scene
CASES = [("D", t) for t in TASK_NAMES] + [
    ("A", "close_drawer"),
    ("B", "lift_pink_block_drawer"),
    ("C", "stack_block"),
]
_ENVS: dict[str, TabletopEnv] = {}


def _env(scene: str) -> TabletopEnv:
    if scene not in _ENVS:
        _ENVS[scene] = TabletopEnv(scene, static_size=0, gripper_size=0)
    return _ENVS[scene]


@pytest.fixture(scope="module", autouse=True)
def _close_envs():
    yield
    for e in _ENVS.values():
        e.close()
    _ENVS.clear()


@pytest.mark.parametrize(("scene", "task"), CASES)
def test_expert_solves_and_idle_does_not(scene, task):
    env, oracle = _env(scene), Tasks()
    rng = np.random.default_rng(1)
    assert measure.prepare(env, task, rng)
    start = env.get_info()
    hold = np.array([0, 0, 0, 0, 0, 0, env.gripper_action])  # do nothing (keeps a held block held)
    for _ in range(40):
        _, _, _, info = env.step(hold)
        assert not oracle.get_task_info_for_set(start, info, {task}), "doing nothing solved the task"
    ok, steps = measure.run_expert(env, ScriptedExpert(env), task)
    assert ok, f"expert failed {task} in scene {scene}"
    assert steps < measure.EP_LEN


def test_expert_contract_and_symbolic_state():
    env = _env("D")
    with pytest.raises(ValueError):
        ScriptedExpert(env).reset("fly_away")
    with pytest.raises(RuntimeError):
        ScriptedExpert(env).act(None)
    cond = {"led": 0, "lightbulb": 1, "slider": "left", "drawer": "closed",
            "red_block": "table", "blue_block": "slider_right", "pink_block": "table", "grasped": 0}  # fmt: skip
    from gevrm_cli.sim.scene import state_for_initial_condition

    env.reset(*state_for_initial_condition("D", cond))
    s = symbolic_state(env)
    assert {k: s[k] for k in cond} == cond
    tasks = feasible_tasks(env, s)
    assert "lift_blue_block_slider" in tasks and "open_drawer" in tasks and "turn_off_lightbulb" in tasks
    assert "close_drawer" not in tasks and "place_in_slider" not in tasks
    ex = ScriptedExpert(env)
    ex.reset("turn_on_led")
    a = ex.act(None)
    assert a.shape == (7,) and np.all(np.abs(a[:6]) <= 1) and a[6] in (-1.0, 1.0)
