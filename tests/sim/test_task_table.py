"""gevrm's one task table (gevrm_cli.task_table) against CALVIN's published one.

``PUBLISHED_ORDER`` and ``PUBLISHED_ORACLE`` are copied verbatim from the reference notes (calvin.md §2.3
"Exact dict order" and the first two columns of the §2.5 oracle table, transcribed there from
``calvin_agent/evaluation/multistep_sequences.py`` and ``conf/.../new_playtable_tasks.yaml``); where the
notes are on this machine, the copy is checked against them too. The table rows are parsed as written
(``{red,blue,pink}``, ``{c}``, ``block_c``, ``(…, 1, 0)``), so a typo in either place fails here.
"""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path
from typing import Any

import pytest

from gevrm_cli.evaluation.sequences import SYMBOLIC_TASKS
from gevrm_cli.sim.tasks import Tasks
from gevrm_cli.task_table import TASK_NAMES, TASK_SPECS

REFERENCE = Path("/work/shared/reference/calvin.md")

PUBLISHED_ORDER = """\
`rotate_red_block_right, rotate_red_block_left, rotate_blue_block_right, rotate_blue_block_left,
rotate_pink_block_right, rotate_pink_block_left, push_red_block_right, push_red_block_left,
push_blue_block_right, push_blue_block_left, push_pink_block_right, push_pink_block_left, move_slider_left,
move_slider_right, open_drawer, close_drawer, lift_red_block_table, lift_red_block_slider,
lift_red_block_drawer, lift_blue_block_table, lift_blue_block_slider, lift_blue_block_drawer,
lift_pink_block_table, lift_pink_block_slider, lift_pink_block_drawer, place_in_slider, place_in_drawer,
stack_block, unstack_block, turn_on_lightbulb, turn_off_lightbulb, turn_on_led, turn_off_led, push_into_drawer`."""

PUBLISHED_ORACLE = """\
| rotate_{red,blue,pink}_block_right (0,2,4) | `rotate_object(block_c, -60)` |
| rotate_…_left (1,3,5) | `rotate_object(block_c, 60)` |
| push_{c}_block_right (6,8,10) | `push_object(block_c, 0.1, 0)` |
| push_{c}_block_left (7,9,11) | `push_object(block_c, -0.1, 0)` |
| move_slider_left (12) | `move_door_rel('base__slide', 0.15)` |
| move_slider_right (13) | `move_door_rel('base__slide', -0.15)` |
| open_drawer (14) | `move_door_rel('base__drawer', 0.12)` |
| close_drawer (15) | `move_door_rel('base__drawer', -0.12)` |
| lift_{c}_block_table (16,19,22) | `lift_object(block_c, 0.05, 'table', 'base_link')` |
| lift_{c}_block_slider (17,20,23) | `lift_object(block_c, 0.03, 'table', 'plank_link')` |
| lift_{c}_block_drawer (18,21,24) | `lift_object(block_c, 0.05, 'table', 'drawer_link')` |
| place_in_slider (25) | `place_object('table', 'plank_link')` |
| place_in_drawer (26) | `place_object('table', 'drawer_link')` |
| stack_block (27) | `stack_objects(max_vel=1)` |
| unstack_block (28) | `unstack_objects(max_vel=1)` |
| turn_on_lightbulb (29) / turn_off_lightbulb (30) | `toggle_light('lightbulb', 0, 1)` / `(…, 1, 0)` |
| turn_on_led (31) / turn_off_led (32) | `toggle_light('led', 0, 1)` / `(…, 1, 0)` |
| push_into_drawer (33) | `push_object_into(['block_red','block_blue','block_pink'], 'table', 'base_link', 'table', 'drawer_link')` |"""

PUBLISHED_DEFAULTS = (
    "Default args not overridden: `rotate_object(x_y_threshold=30, z_threshold=180, movement_threshold=0.1)`."
)

COLORS = ("red", "blue", "pink")  # the order of the ids in a (0,2,4)-style cell


def _call(text: str, color: str | None, previous: tuple[str, list[Any], dict[str, Any]] | None):
    """``method(args)`` as (method, positional args, keyword args); ``(…, a, b)`` repeats the previous
    call's method and first argument; ``block_c`` is the block of the row's colour."""
    if text.startswith("(…,"):
        assert previous is not None
        text = f"{previous[0]}({previous[1][0]!r}, {text[3:]}"
    node = ast.parse(text.replace("block_c", repr(f"block_{color}")), mode="eval").body
    assert isinstance(node, ast.Call) and isinstance(node.func, ast.Name), text
    return (
        node.func.id,
        [ast.literal_eval(a) for a in node.args],
        {k.arg: ast.literal_eval(k.value) for k in node.keywords},
    )


def _parse_oracle(rows: str) -> dict[int, tuple[str, str, list[Any], dict[str, Any]]]:
    """Task id -> (name, method, args, kwargs) from the §2.5 rows."""
    out: dict[int, tuple[str, str, list[Any], dict[str, Any]]] = {}
    for row in rows.splitlines():
        task_cell, call_cell = (c.strip() for c in row.strip("|").split(" | "))
        calls = re.findall(r"`([^`]*)`", call_cell)
        parts = task_cell.split(" / ")
        previous = None
        for i, part in enumerate(parts):
            m = re.fullmatch(r"(\S+) \((\d+(?:,\d+)*)\)", part)
            assert m, part
            template, ids = m.group(1), [int(x) for x in m.group(2).split(",")]
            call = calls[i] if len(calls) == len(parts) else calls[0]
            for j, task_id in enumerate(ids):
                color = COLORS[j] if len(ids) == 3 else None
                name = template.replace("{red,blue,pink}", str(color)).replace("{c}", str(color))
                name = name.replace("…", f"{color}_block")
                method, args, kwargs = _call(call, color, previous)
                out[task_id] = (name, method, args, kwargs)
            previous = (method, args, kwargs)
    return out


def _default(method: str, arg: str) -> Any:
    return inspect.signature(getattr(Tasks, method)).parameters[arg].default


def test_names_and_ids_are_calvins() -> None:
    published = [s.strip() for s in PUBLISHED_ORDER.strip("`.").replace("\n", " ").split(",")]
    assert len(published) == 34
    assert list(TASK_NAMES) == published
    assert Tasks().task_to_id == {name: i for i, name in enumerate(published)}
    # the symbolic task model that draws the evaluation chains names the same tasks in the same order
    assert tuple(SYMBOLIC_TASKS) == TASK_NAMES


def test_oracle_calls_are_calvins() -> None:
    oracle = _parse_oracle(PUBLISHED_ORACLE)
    assert sorted(oracle) == list(range(34))
    for task_id, (name, method, args, kwargs) in oracle.items():
        assert TASK_NAMES[task_id] == name
        assert TASK_SPECS[name] == [method, *args], name
        for k, v in kwargs.items():  # written out in the notes, left to the method's default in the YAML
            assert _default(method, k) == v, (name, k)
    defaults = _call(PUBLISHED_DEFAULTS.split("`")[1], None, None)
    assert defaults[0] == "rotate_object"
    assert {k: _default("rotate_object", k) for k in defaults[2]} == defaults[2]


def test_the_parser_notices_a_wrong_table() -> None:
    oracle = _parse_oracle(PUBLISHED_ORACLE.replace("(…, 1, 0)", "(…, 0, 1)", 1))
    assert oracle[30] == ("turn_off_lightbulb", "toggle_light", ["lightbulb", 0, 1], {})
    assert TASK_SPECS["turn_off_lightbulb"] != [oracle[30][1], *oracle[30][2]]
    assert _parse_oracle(PUBLISHED_ORACLE)[21][2] == ["block_blue", 0.05, "table", "drawer_link"]


@pytest.mark.skipif(
    not REFERENCE.is_file(), reason=f"{REFERENCE} (the reference notes) is not on this machine"
)
def test_the_copies_match_the_reference_notes() -> None:
    text = REFERENCE.read_text()
    assert PUBLISHED_ORDER in text
    assert PUBLISHED_DEFAULTS in text
    rows = {" | ".join(line.split(" | ")[:2]) + " |" for line in text.splitlines() if line.startswith("| ")}
    for row in PUBLISHED_ORACLE.splitlines():
        assert row in rows, row
