"""``--perturb instruction``: what each subtask's instruction says, at five severities, and who listens.

| level | the instruction of a subtask |
|---|---|
| 1 | CALVIN's unseen validation phrasing (what a clean run gives: the control of the axis) |
| 2 | level 1 with words swapped for synonyms (`SYNONYMS`; at least one word changes) |
| 3 | a reordered or rephrased sentence for the same task (`REPHRASED`; none is a training phrase) |
| 4 | level 3 with an irrelevant clause added (`CLAUSES`; none names anything a task is about) |
| 5 | the validation phrasing of a *different* task, feasible in the state the chain is in (another category) |

Success is still judged on the chain's own task at every level, so at level 5 a policy that solves
the original task ignored the language; each subtask's record says whether the given (other) task
was solved instead (``given_task_solved``: the policy followed the instruction). ``paper`` means
level 3. The draws come from the chain's seed, three numbers per subtask whatever the level
(common random numbers across levels).

A policy or goal source that takes no language (the scripted expert, the random policy, GEVRM with
oracle goals) is reported as "not language-conditioned" rather than as robust: `language_use`
reads it from the policy's ``describe()`` (a ``language_conditioned`` key, which any ``module:Class``
policy may set, or the known policies' fields; for ``ws://`` the identity ``gevrm serve`` sends).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np

from gevrm_cli.evaluation.sequences import SYMBOLIC_TASKS, TASK_CATEGORIES, _matches
from gevrm_cli.instructions import TASK_INPUTS, VAL_INSTRUCTIONS

INSTRUCTION = "instruction"
PAPER_EQUIVALENT = 3
KINDS = ("validation", "synonyms", "rephrased", "irrelevant_clause", "other_task")

# Word -> synonyms, for the words of CALVIN's validation instructions (level 2).
SYNONYMS: dict[str, tuple[str, ...]] = {
    "push": ("shove", "nudge"), "pull": ("tug", "draw"), "sliding": ("movable",), "door": ("panel",),
    "side": ("part",), "handle": ("grip",), "store": ("put", "stow"), "grasped": ("held", "gripped"),
    "block": ("cube", "brick"), "cabinet": ("cupboard",), "slide": ("shove",), "falls": ("drops",),
    "stack": ("pile",), "stacked": ("piled",), "remove": ("take away",), "use": ("operate",),
    "switch": ("lever",), "bulb": ("lamp",), "press": ("hit", "push"), "button": ("knob",),
    "take": ("grab", "seize"), "rotate": ("turn", "twist"), "grasp": ("grab", "seize"),
    "lift": ("raise", "pick up"), "from": ("out of",), "go": ("now",), "light": ("lamp",),
}  # fmt: skip

# Reordered or rephrased sentences (level 3); {c} is the block's colour, {d} the direction.
REPHRASED: dict[str, tuple[str, ...]] = {
    "move_slider": ("to the {d} side, push the sliding door", "the sliding door has to go to the {d} side"),
    "open_drawer": ("the drawer: pull its handle so that it opens", "by pulling the handle, open the drawer"),
    "close_drawer": ("the drawer: push its handle so that it closes", "by pushing the handle, close the drawer"),
    "place_in_slider": ("into the sliding cabinet, store the block you grasped",
                        "the block you have grasped goes into the sliding cabinet"),
    "place_in_drawer": ("into the drawer, store the block you grasped",
                        "the block you have grasped goes into the drawer"),
    "push_into_drawer": ("into the drawer the block should fall: slide it there",
                         "slide the block so that it drops into the drawer"),
    "stack_block": ("on top of another block, stack the one you grasped",
                    "the block you have grasped goes on top of another block"),
    "unstack_block": ("the block on top of the stack: remove it", "off the stack, remove the upper block"),
    "turn_lightbulb": ("to turn {d} the light bulb, use the switch", "the light bulb should be {d}: use the switch"),
    "turn_led": ("to turn {d} the led light, press the button", "the led light should be {d}: press the button"),
    "rotate": ("to the {d}, rotate the {c} block after taking it", "the {c} block: take it and turn it to the {d}"),
    "push": ("to the {d}, push the {c} block", "the {c} block should be pushed to the {d}"),
    "lift_table": ("the {c} block: grasp it and lift it", "lift up the {c} block once you have grasped it"),
    "lift_slider": ("from the sliding cabinet, lift the {c} block", "the {c} block in the sliding cabinet: lift it"),
    "lift_drawer": ("from the drawer, take the {c} block", "the {c} block in the drawer: take it out"),
}  # fmt: skip

# Irrelevant clauses (level 4): about nothing any of the 34 tasks is about.
CLAUSES = (
    ", and do not mind the camera",
    ", while the robot stays on its pedestal",
    "; the weather outside is sunny",
    ", and take your time",
    ", even though the wall is white",
    "; nobody is watching",
)


def level_of(severity: int | str) -> int:
    return PAPER_EQUIVALENT if severity == "paper" else int(severity)


def _family(task: str) -> tuple[str, dict[str, str]]:
    """The `REPHRASED` key of ``task`` and its fields."""
    m = re.fullmatch(r"(rotate|push)_(red|blue|pink)_block_(left|right)", task)
    if m:
        return m.group(1), {"c": m.group(2), "d": m.group(3)}
    m = re.fullmatch(r"lift_(red|blue|pink)_block_(table|slider|drawer)", task)
    if m:
        return f"lift_{m.group(2)}", {"c": m.group(1)}
    m = re.fullmatch(r"move_slider_(left|right)", task)
    if m:
        return "move_slider", {"d": m.group(1)}
    m = re.fullmatch(r"turn_(on|off)_(lightbulb|led)", task)
    if m:
        return f"turn_{m.group(2)}", {"d": m.group(1)}
    return task, {}


def synonyms(text: str, rng: np.random.Generator) -> str:
    """``text`` with each word of `SYNONYMS` replaced by one of its synonyms (lower case)."""
    words = text.lower().split()
    subs = [i for i, w in enumerate(words) if w in SYNONYMS]
    for i in subs:
        choices = SYNONYMS[words[i]]
        words[i] = choices[int(rng.integers(len(choices)))]
    return " ".join(words)


def rephrased(task: str, u: float) -> str:
    family, fields = _family(task)
    options = REPHRASED[family]
    return options[min(int(u * len(options)), len(options) - 1)].format(**fields)


def apply_effect(state: dict[str, Any], task: str) -> dict[str, Any]:
    """The symbolic state after ``task`` (its one applicable branch; unchanged if none applies)."""
    for branch in SYMBOLIC_TASKS[task]:
        if _matches(state, branch["condition"]):
            return {**state, **branch["effect"]}
    return dict(state)


def other_task(state: dict[str, Any], task: str, u: float) -> str | None:
    """Another task with exactly one applicable branch in ``state``, of another category when there is
    one (holding a block leaves only the places to put it); None if no other task is feasible."""
    feasible = [
        t
        for t in SYMBOLIC_TASKS
        if t != task and sum(_matches(state, b["condition"]) for b in SYMBOLIC_TASKS[t]) == 1
    ]
    options = [t for t in feasible if TASK_CATEGORIES[t] != TASK_CATEGORIES[task]] or feasible
    return options[min(int(u * len(options)), len(options) - 1)] if options else None


def chain_instructions(
    condition: dict[str, Any], tasks: list[str] | tuple[str, ...], severity: int | str, seed: int
) -> list[dict[str, Any]]:
    """Per subtask: the instruction given at ``severity`` and what it is (the chain's record)."""
    level = level_of(severity)
    rng = np.random.default_rng(seed)
    state = dict(condition)
    out = []
    for task in tasks:
        u_phrase, u_clause, u_task = (float(x) for x in rng.random(3))
        words = np.random.default_rng(int(rng.integers(2**32)))  # drawn at every level: CRN
        val = VAL_INSTRUCTIONS[task]
        given, text = task, val
        if level == 2:
            text = synonyms(val, words)
        elif level in (3, 4):
            text = rephrased(task, u_phrase)
            if level == 4:
                text += CLAUSES[min(int(u_clause * len(CLAUSES)), len(CLAUSES) - 1)]
        elif level == 5:
            given = other_task(state, task, u_task) or task
            text = VAL_INSTRUCTIONS[given]
        kind = KINDS[level - 1] if given != task or level < 5 else "validation (no other task is feasible)"
        out.append({"task": task, "level": level, "kind": kind, "instruction": text, "given_task": given})
        state = apply_effect(state, task)  # the chain goes on only if the task was solved
    return out


Rule = Callable[[dict[str, Any], str, str], "tuple[bool, str] | None"]
"""(identity, name, class) -> (reads the input, why), or None when the identity does not tell."""


def input_use(policy: dict[str, Any] | None, key: str, rule: Rule) -> dict[str, Any]:
    """Whether a policy (its identity in results.json) reads an input: ``{key: True | False | None,
    "why": ...}`` from its ``describe()[key]`` when it says, the served policy's identity for a ``ws://``
    policy served by `gevrm serve`, else ``rule`` over the known policies; None: unknown."""
    policy = policy or {}
    if key in policy:
        return {key: bool(policy[key]), "why": "the policy's describe() says so"}
    served = (policy.get("server") or {}).get("policy") if isinstance(policy.get("server"), dict) else None
    if isinstance(served, dict):  # a ws:// policy served by `gevrm serve`: its metadata names the policy
        return input_use(served, key, rule)
    verdict = rule(policy, str(policy.get("name", "")), str(policy.get("class", "")))
    if verdict is None:
        return {key: None, "why": f"unknown: describe() has no {key} key"}
    return {key: verdict[0], "why": verdict[1]}


def _language_rule(policy: dict[str, Any], name: str, cls: str) -> tuple[bool, str] | None:
    if name == "expert" or cls.endswith("ScriptedExpert"):
        return False, "the scripted expert reads the task from the simulator"
    if name == "random" or cls.endswith("RandomPolicy"):
        return False, "the random policy ignores its input"
    lookup = " (the task input is a lookup of the exact instruction string)"
    if policy.get("kind") in ("state", "state_diffusion"):  # privileged-state baselines: no goal images
        return True, "its only language is the task input" + lookup
    if policy.get("goals") == "oracle":
        why = "goals=oracle: the goal source replays the expert on the true task and takes no language"
        return False, why + lookup if TASK_INPUTS & set(policy.get("lowdim") or []) else why
    if policy.get("goals") == "planner":
        return True, "the planner is conditioned on the instruction"
    return None


def language_use(policy: dict[str, Any] | None) -> dict[str, Any]:
    """Whether the policy (its identity in results.json) reads the instruction: True, False or None
    (unknown: a ws:// or module:Class policy whose ``describe()`` does not say)."""
    return input_use(policy, "language_conditioned", _language_rule)
