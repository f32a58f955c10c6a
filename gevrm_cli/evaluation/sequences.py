"""CALVIN's evaluation chains and initial conditions, reproduced exactly (no pyhash, no pool).

The 1000 chains of 5 subtasks come from ``calvin_agent/evaluation/multistep_sequences.py::get_sequences``
(docs/calvin.md §2.2–2.3): 192 symbolic initial states, per-state legacy-numpy sampling seeded with the
state index, a symbolic check that each task has exactly one applicable branch, then a seed-0 shuffle.
``calvin_scene_state`` is ``utils.py::get_env_state_for_initial_condition`` (docs/calvin.md §2.4) with a
pyhash-compatible FNV-1, so a real ``calvin_env`` can be reset exactly as CALVIN does.

    chains = get_sequences(1000)          # [(initial_state_dict, (task, task, task, task, task)), ...]
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.instructions import VAL_INSTRUCTIONS
from gevrm_cli.sim.scene import calvin_initial_states

NUM_SEQUENCES = 1000  # calvin evaluate_policy.py
SEQUENCE_LENGTH = 5
EP_LEN = 360  # steps per subtask (12 s at 30 Hz)
# docs/calvin.md §2.2: sha256 of json.dumps([[state, list(seq)], ...], separators=(",", ":"))
SEQUENCES_SHA256 = "604957a8a2d3102941b278df07df4950bc41f340ed959077b20467d5f692318a"

BLOCKS = ("red_block", "blue_block", "pink_block")


def _branch(condition: dict[str, Any], effect: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {"condition": condition, "effect": effect}


def _build_tasks() -> tuple[dict[str, list[dict[str, dict[str, Any]]]], dict[str, int]]:
    """The symbolic task model of multistep_sequences.py, in its dict order (= the oracle's task ids 0–33)."""
    tasks: dict[str, list[dict[str, dict[str, Any]]]] = {}
    cats: dict[str, int] = {}
    colors = ("red", "blue", "pink")
    for c in colors:
        for d in ("right", "left"):
            tasks[f"rotate_{c}_block_{d}"] = [_branch({f"{c}_block": "table", "grasped": 0}, {})]
            cats[f"rotate_{c}_block_{d}"] = 1
    for c in colors:
        for d in ("right", "left"):
            tasks[f"push_{c}_block_{d}"] = [_branch({f"{c}_block": "table", "grasped": 0}, {})]
            cats[f"push_{c}_block_{d}"] = 1
    tasks["move_slider_left"] = [_branch({"slider": "right", "grasped": 0}, {"slider": "left"})]
    tasks["move_slider_right"] = [_branch({"slider": "left", "grasped": 0}, {"slider": "right"})]
    tasks["open_drawer"] = [_branch({"drawer": "closed", "grasped": 0}, {"drawer": "open"})]
    tasks["close_drawer"] = [_branch({"drawer": "open", "grasped": 0}, {"drawer": "closed"})]
    cats.update(move_slider_left=2, move_slider_right=2, open_drawer=3, close_drawer=3)
    for c in colors:
        b = f"{c}_block"
        grasp = {b: "grasped", "grasped": 1}
        tasks[f"lift_{b}_table"] = [_branch({b: "table", "grasped": 0}, grasp)]
        tasks[f"lift_{b}_slider"] = [
            _branch({b: "slider_left", "slider": "right", "grasped": 0}, grasp),
            _branch({b: "slider_right", "slider": "left", "grasped": 0}, grasp),
        ]
        tasks[f"lift_{b}_drawer"] = [_branch({b: "drawer", "drawer": "open", "grasped": 0}, grasp)]
        cats[f"lift_{b}_table"], cats[f"lift_{b}_slider"], cats[f"lift_{b}_drawer"] = 4, 5, 6
    # The block lands in the side of the cabinet the door leaves open.
    tasks["place_in_slider"] = [
        _branch({b: "grasped", "slider": s, "grasped": 1}, {b: f"slider_{s}", "grasped": 0})
        for b in BLOCKS
        for s in ("right", "left")
    ]
    tasks["place_in_drawer"] = [
        _branch({b: "grasped", "drawer": "open", "grasped": 1}, {b: "drawer", "grasped": 0}) for b in BLOCKS
    ]
    pairs = [(x, y) for x in BLOCKS for y in BLOCKS if x != y]
    tasks["stack_block"] = [
        _branch(
            {x: "grasped", y: "table", "grasped": 1}, {x: "stacked_top", y: "stacked_bottom", "grasped": 0}
        )
        for x, y in pairs
    ]
    tasks["unstack_block"] = [
        _branch({x: "stacked_top", y: "stacked_bottom", "grasped": 0}, {x: "table", y: "table"})
        for x, y in pairs
    ]
    cats.update(place_in_slider=7, place_in_drawer=7, stack_block=10, unstack_block=11)
    tasks["turn_on_lightbulb"] = [_branch({"lightbulb": 0, "grasped": 0}, {"lightbulb": 1})]
    tasks["turn_off_lightbulb"] = [_branch({"lightbulb": 1, "grasped": 0}, {"lightbulb": 0})]
    tasks["turn_on_led"] = [_branch({"led": 0, "grasped": 0}, {"led": 1})]
    tasks["turn_off_led"] = [_branch({"led": 1, "grasped": 0}, {"led": 0})]
    cats.update(turn_on_lightbulb=8, turn_off_lightbulb=8, turn_on_led=8, turn_off_led=8)
    sides = ["slider_right", "slider_left"]
    tasks["push_into_drawer"] = [
        _branch(
            {b: "table", **{o: sides for o in BLOCKS if o != b}, "drawer": "open", "grasped": 0},
            {b: "drawer", "grasped": 0},
        )
        for b in BLOCKS
    ]
    cats["push_into_drawer"] = 9
    return tasks, cats


SYMBOLIC_TASKS, TASK_CATEGORIES = _build_tasks()
TASK_NAMES: tuple[str, ...] = tuple(SYMBOLIC_TASKS)

# conf/annotations/new_playtable_validation.yaml, element [0] of each list (docs/calvin.md §2.6).
VALIDATION_INSTRUCTIONS = VAL_INSTRUCTIONS


def _matches(state: dict[str, Any], condition: dict[str, Any]) -> bool:
    for k, v in condition.items():
        if isinstance(v, list):
            if state[k] not in v:
                return False
        elif state[k] != v:
            return False
    return True


def check_sequence(state: dict[str, Any], seq: tuple[str, ...] | list[str]) -> bool:
    """True if every task has exactly one applicable branch in turn and the categories are distinct."""
    for name in seq:
        nxt = [{**state, **br["effect"]} for br in SYMBOLIC_TASKS[name] if _matches(state, br["condition"])]
        if len(nxt) != 1:
            return False
        state = nxt[0]
    cats = [TASK_CATEGORIES[n] for n in seq]
    return len(cats) == len(set(cats))


def initial_states() -> list[dict[str, Any]]:
    """The 192 symbolic initial states in CALVIN's enumeration order."""
    return calvin_initial_states()


def _sequences_for_state(state: dict[str, Any], n: int, index: int) -> list[tuple[str, ...]]:
    """``get_sequences_for_state2``: ``np.random.seed(index)``, then rejection sampling of 5-task chains."""
    rs = np.random.RandomState(index)
    order = np.arange(len(TASK_NAMES))
    cats = [TASK_CATEGORIES[t] for t in TASK_NAMES]
    out: list[tuple[str, ...]] = []
    while len(out) < n:
        # Legacy choice(a, 5, replace=False) is permutation(len(a))[:5], i.e. one shuffle of an arange:
        # the same draws from the stream, without re-building a string array on every try.
        perm = order.copy()
        rs.shuffle(perm)
        idx = perm[:SEQUENCE_LENGTH].tolist()
        if len({cats[i] for i in idx}) != SEQUENCE_LENGTH:  # cheap necessary condition of check_sequence
            continue
        seq = tuple(TASK_NAMES[i] for i in idx)
        if check_sequence(state, seq):
            out.append(seq)
    return out


def state_counts(num_sequences: int) -> list[int]:
    """Chains per initial state: ``np.array_split(range(num_sequences), 192)`` sizes."""
    return [len(a) for a in np.array_split(np.arange(num_sequences), len(initial_states()))]


def generate_sequences(num_sequences: int) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """Run CALVIN's sampler from scratch (about a minute for 1000 chains on one core)."""
    states = initial_states()
    pairs: list[tuple[dict[str, Any], tuple[str, ...]]] = []
    for i, (state, n) in enumerate(zip(states, state_counts(num_sequences))):
        pairs.extend((dict(state), seq) for seq in _sequences_for_state(state, n, i))
    # CALVIN shuffles under temp_seed(0) set in the parent before the pool runs: reseed 0 right here.
    np.random.RandomState(0).shuffle(pairs)
    return pairs


def _frozen_path() -> Path:
    return Path(__file__).with_name("calvin_sequences.json")


def write_frozen(path: Path | None = None) -> Path:
    """Regenerate the shipped 1000-chain file (state index + task ids per chain)."""
    chains = generate_sequences(NUM_SEQUENCES)
    digest = sequences_sha256(chains)
    if digest != SEQUENCES_SHA256:
        raise RuntimeError(f"regenerated chains hash {digest}, expected {SEQUENCES_SHA256}")
    keys = [json.dumps(s, sort_keys=True) for s in initial_states()]
    rows = [
        [keys.index(json.dumps(s, sort_keys=True)), [TASK_NAMES.index(t) for t in seq]] for s, seq in chains
    ]
    path = path or _frozen_path()
    path.write_text(json.dumps({"sha256": digest, "source": "calvin multistep_sequences.get_sequences(1000)",
                                "chains": rows}, separators=(",", ":")) + "\n")  # fmt: skip
    return path


@functools.lru_cache(maxsize=1)
def _frozen() -> str:
    data = json.loads(_frozen_path().read_text())
    states = initial_states()
    chains = [(states[i], tuple(TASK_NAMES[t] for t in seq)) for i, seq in data["chains"]]
    digest = sequences_sha256(chains)
    if digest != SEQUENCES_SHA256 or data["sha256"] != SEQUENCES_SHA256:
        raise RuntimeError(
            f"{_frozen_path()}: chain list hash {digest} != {SEQUENCES_SHA256}; reinstall gevrm"
        )
    return json.dumps([[s, list(seq)] for s, seq in chains])


def get_sequences(num_sequences: int = NUM_SEQUENCES) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """CALVIN's ``get_sequences(num_sequences)``: ``[(initial_state, five_task_names), ...]`` (fresh dicts).

    1000 (the protocol) is read from the shipped, hash-checked file; other counts are sampled afresh.
    """
    if num_sequences < 1:
        raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
    if num_sequences != NUM_SEQUENCES:
        return generate_sequences(int(num_sequences))
    return [(s, tuple(seq)) for s, seq in json.loads(_frozen())]


@functools.lru_cache(maxsize=4)
def _eval_chains_frozen(n: int) -> tuple[tuple[str, tuple[str, ...]], ...]:
    chains = get_sequences(NUM_SEQUENCES)[:n] if n <= NUM_SEQUENCES else get_sequences(n)
    return tuple((json.dumps(s), seq) for s, seq in chains)


def eval_chains(n: int) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """The chains an ``n``-chain evaluation runs: the first ``n`` of CALVIN's 1000 (a shuffled list).

    Why a prefix and not ``get_sequences(n)``: CALVIN's ``get_sequences(10)`` gives one chain for each of
    the first 10 enumerated states (all with led=0, lightbulb=0), a biased subset; the prefix of the
    shuffled 1000 is a uniform sample and stays a subset of the full protocol. Above 1000, ``get_sequences(n)``.
    """
    if n < 1:
        raise ValueError(f"chains must be >= 1, got {n}")
    return [(json.loads(s), seq) for s, seq in _eval_chains_frozen(int(n))]


def sequences_sha256(chains: list[tuple[dict[str, Any], tuple[str, ...]]]) -> str:
    """The docs/calvin.md §2.2 fingerprint of a chain list."""
    text = json.dumps([[s, list(seq)] for s, seq in chains], separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def fnv1_32(data: str | bytes) -> int:
    """pyhash's ``fnv1_32()``: FNV-1 from basis 0 (not the offset basis); ``str`` hashed as UTF-16-LE.

    Checked against pyhash's own vectors (docs/calvin.md §2.4): b"test" → 3698262380, "test" → 3910690890.
    """
    raw = data.encode("utf-16-le") if isinstance(data, str) else bytes(data)
    h = 0
    for byte in raw:
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


# calvin utils.py::get_env_state_for_initial_condition constants (scene D coordinates).
CALVIN_ROBOT_OBS = np.array(
    [0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963, -1.21779124,
     1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0]
)  # fmt: skip
_SLIDER_LEFT = (-2.40851662e-01, 9.24044687e-02, 4.60990009e-01)
_SLIDER_RIGHT = (7.03416330e-02, 9.24044687e-02, 4.60990009e-01)
_TABLE_SLOTS = (
    (5.00000896e-02, -1.20000177e-01, 4.59990009e-01),
    (2.29995412e-01, -1.19995140e-01, 4.59990010e-01),
)


def calvin_seed(condition: dict[str, Any]) -> int:
    """The temporary numpy seed CALVIN derives from a condition: fnv1_32(str(dict.values()))."""
    return fnv1_32(str(condition.values()))


def calvin_scene_state(condition: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``get_env_state_for_initial_condition`` for the real CALVIN scene D: ``(robot_obs, scene_obs)``."""
    rs = np.random.RandomState(calvin_seed(condition))  # temp_seed: the global state is never touched
    slots = [list(t) for t in _TABLE_SLOTS]
    rs.shuffle(slots)
    scene = np.zeros(24)
    scene[0] = 0.28 if condition["slider"] == "left" else 0.0
    scene[1] = 0.22 if condition["drawer"] == "open" else 0.0
    scene[3] = 0.088 if condition["lightbulb"] == 1 else 0.0
    scene[4], scene[5] = condition["lightbulb"], condition["led"]

    def place(value: str, table_slot: list[float]) -> list[float]:
        if value == "slider_left":
            return list(_SLIDER_LEFT)
        if value == "slider_right":
            return list(_SLIDER_RIGHT)
        return table_slot

    red_on_table = condition["red_block"] == "table"
    scene[6:9] = place(condition["red_block"], slots[0])
    scene[12:15] = place(condition["blue_block"], slots[1] if red_on_table else slots[0])
    scene[18:21] = place(condition["pink_block"], slots[1])
    for idx in (11, 17, 23):  # yaws, always three draws in the order red, blue, pink
        scene[idx] = rs.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
    return CALVIN_ROBOT_OBS.copy(), scene
