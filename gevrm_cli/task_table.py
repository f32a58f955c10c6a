"""CALVIN's 34 tasks, the one table all of gevrm reads (docs/calvin.md §2.5, ``new_playtable_tasks.yaml``).

``TASK_SPECS`` is calvin_env's ``Tasks`` config, ``name: [oracle method, *args]``; its order gives the task
ids 0-33 (the same order as the symbolic task model of ``multistep_sequences.py``, docs/calvin.md §2.3). The
builtin oracle (`sim.tasks.Tasks`) binds it to our env, the ``--env calvin`` adapter sends it to the
calvin_env server at start-up (that server runs in another Python, without gevrm), and the policy's
task one-hot uses ``TASK_NAMES``. Plain data with no imports, so any layer may import it;
tests/sim/test_task_table.py pins it to CALVIN's published list.
"""

from __future__ import annotations

from typing import Any

TASK_SPECS: dict[str, list[Any]] = {
    "rotate_red_block_right": ["rotate_object", "block_red", -60],  # 0
    "rotate_red_block_left": ["rotate_object", "block_red", 60],  # 1
    "rotate_blue_block_right": ["rotate_object", "block_blue", -60],  # 2
    "rotate_blue_block_left": ["rotate_object", "block_blue", 60],  # 3
    "rotate_pink_block_right": ["rotate_object", "block_pink", -60],  # 4
    "rotate_pink_block_left": ["rotate_object", "block_pink", 60],  # 5
    "push_red_block_right": ["push_object", "block_red", 0.1, 0],  # 6
    "push_red_block_left": ["push_object", "block_red", -0.1, 0],  # 7
    "push_blue_block_right": ["push_object", "block_blue", 0.1, 0],  # 8
    "push_blue_block_left": ["push_object", "block_blue", -0.1, 0],  # 9
    "push_pink_block_right": ["push_object", "block_pink", 0.1, 0],  # 10
    "push_pink_block_left": ["push_object", "block_pink", -0.1, 0],  # 11
    "move_slider_left": ["move_door_rel", "base__slide", 0.15],  # 12
    "move_slider_right": ["move_door_rel", "base__slide", -0.15],  # 13
    "open_drawer": ["move_door_rel", "base__drawer", 0.12],  # 14
    "close_drawer": ["move_door_rel", "base__drawer", -0.12],  # 15
    "lift_red_block_table": ["lift_object", "block_red", 0.05, "table", "base_link"],  # 16
    "lift_red_block_slider": ["lift_object", "block_red", 0.03, "table", "plank_link"],  # 17
    "lift_red_block_drawer": ["lift_object", "block_red", 0.05, "table", "drawer_link"],  # 18
    "lift_blue_block_table": ["lift_object", "block_blue", 0.05, "table", "base_link"],  # 19
    "lift_blue_block_slider": ["lift_object", "block_blue", 0.03, "table", "plank_link"],  # 20
    "lift_blue_block_drawer": ["lift_object", "block_blue", 0.05, "table", "drawer_link"],  # 21
    "lift_pink_block_table": ["lift_object", "block_pink", 0.05, "table", "base_link"],  # 22
    "lift_pink_block_slider": ["lift_object", "block_pink", 0.03, "table", "plank_link"],  # 23
    "lift_pink_block_drawer": ["lift_object", "block_pink", 0.05, "table", "drawer_link"],  # 24
    "place_in_slider": ["place_object", "table", "plank_link"],  # 25
    "place_in_drawer": ["place_object", "table", "drawer_link"],  # 26
    "stack_block": ["stack_objects"],  # 27
    "unstack_block": ["unstack_objects"],  # 28
    "turn_on_lightbulb": ["toggle_light", "lightbulb", 0, 1],  # 29
    "turn_off_lightbulb": ["toggle_light", "lightbulb", 1, 0],  # 30
    "turn_on_led": ["toggle_light", "led", 0, 1],  # 31
    "turn_off_led": ["toggle_light", "led", 1, 0],  # 32
    "push_into_drawer": [
        "push_object_into",
        ["block_red", "block_blue", "block_pink"],
        "table",
        "base_link",
        "table",
        "drawer_link",
    ],  # 33
}

TASK_NAMES: tuple[str, ...] = tuple(TASK_SPECS)
