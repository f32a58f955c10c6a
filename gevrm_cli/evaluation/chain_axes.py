"""Per chain, what the start-state and instruction axes of an arm do: the reset's ``edit``, the
instruction of each subtask and the other oracles watched (`evaluation.start_perturb`,
`evaluation.language`), each drawn from the chain's seed for that axis (`arms.component_seed`).

    edit, start = prepare_start(cfg, "robot-init@3", chain, condition, tasks)
    plan = subtask_plan(cfg, "instruction@5", chain, condition, tasks, start)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gevrm_cli.evaluation import language, start_perturb
from gevrm_cli.evaluation.arms import component_seed, parse_arm
from gevrm_cli.evaluation.language import INSTRUCTION
from gevrm_cli.evaluation.start_perturb import OBJECT_SWAP, ROBOT_INIT


def prepare_start(
    cfg: Any, name: str, chain: int, condition: dict[str, Any], tasks: tuple[str, ...] | list[str]
) -> tuple[Callable[..., Any] | None, dict[str, Any] | None]:
    """(the reset's ``edit(robot_obs, scene_obs)`` or None, the record) of an arm's start-state axes."""
    arm = parse_arm(name)
    if not arm.start:
        return None, None
    seeds = {c: component_seed(cfg.seed, chain, c) for c in arm.start}
    edit, record = start_perturb.start_edit(arm.start, arm.severity, seeds, condition, tasks)
    record.update(components=list(arm.start), severity=arm.severity, seeds=seeds)  # the reset fills in more
    return edit, record


def subtask_plan(
    cfg: Any, name: str, chain: int, condition: dict[str, Any], tasks: tuple[str, ...] | list[str],
    start: dict[str, Any] | None,
) -> list[dict[str, Any]] | None:  # fmt: skip
    """Per subtask: the instruction to give and the other tasks to watch (``check``: label -> task);
    None when the arm changes neither (the rollout then prompts as CALVIN does)."""
    arm = parse_arm(name)
    swap = (start or {}).get(OBJECT_SWAP)
    if not arm.language and swap is None:
        return None
    lang = None
    if arm.language:
        seed = component_seed(cfg.seed, chain, INSTRUCTION)
        lang = language.chain_instructions(condition, tasks, arm.severity, seed)
    plan = []
    for k, task in enumerate(tasks):
        entry: dict[str, Any] = dict(lang[k]) if lang else {"task": task}
        check = {}
        if lang and entry["given_task"] != task:
            check["given_task"] = entry["given_task"]
        if swap is not None:
            entry["memorised_task"] = start_perturb.memorised_task(task, swap["sigma"])
            if entry["memorised_task"] is not None:
                check["memorised_task"] = entry["memorised_task"]
        entry["check"] = check
        plan.append(entry)
    return plan


def start_perturbed(name: str) -> list[str]:
    """Which parts of the first observation an arm changes on purpose (`store.start_state_mismatches`)."""
    arm = parse_arm(name)
    parts = set()
    if ROBOT_INIT in arm.start:
        parts |= {"images", "robot_obs"}
    if OBJECT_SWAP in arm.start:
        parts |= {"images", "scene_obs"}
    return sorted(parts)
