"""Instructions for the 34 tasks: training paraphrases (collected play data) and one validation string.

Shared by the benchmark (collection), training (the task one-hot of the privileged `task` input)
and evaluation (CALVIN's prompts), so it lives beside `task_table`, not inside `sim/`.

The validation instruction of each task is CALVIN's (docs/calvin.md §2.6, ``new_playtable_validation.yaml``,
element [0]) so `gevrm eval` prompts a policy exactly as the CALVIN protocol does. The training
paraphrases are our own, written in CALVIN's style, and never contain the validation string (as in
CALVIN, where validation instructions are not among the training ones).
"""

from __future__ import annotations

import numpy as np

from gevrm_cli.task_table import TASK_NAMES

VAL_INSTRUCTIONS: dict[str, str] = {
    "move_slider_left": "push the sliding door to the left side",
    "move_slider_right": "push the sliding door to the right side",
    "open_drawer": "pull the handle to open the drawer",
    "close_drawer": "push the handle to close the drawer",
    "place_in_slider": "store the grasped block in the sliding cabinet",
    "place_in_drawer": "store the grasped block in the drawer",
    "push_into_drawer": "slide the block that it falls into the drawer",
    "stack_block": "stack the grasped block",
    "unstack_block": "remove the stacked block",
    "turn_on_lightbulb": "use the switch to turn on the light bulb",
    "turn_off_lightbulb": "use the switch to turn off the light bulb",
    "turn_on_led": "press the button to turn on the led light",
    "turn_off_led": "press the button to turn off the led light",
}
for _c in ("red", "blue", "pink"):
    VAL_INSTRUCTIONS[f"rotate_{_c}_block_right"] = f"take the {_c} block and rotate it to the right"
    VAL_INSTRUCTIONS[f"rotate_{_c}_block_left"] = f"take the {_c} block and rotate it to the left"
    VAL_INSTRUCTIONS[f"push_{_c}_block_right"] = f"go push the {_c} block right"
    VAL_INSTRUCTIONS[f"push_{_c}_block_left"] = f"go push the {_c} block left"
    VAL_INSTRUCTIONS[f"lift_{_c}_block_table"] = f"grasp and lift the {_c} block"
    VAL_INSTRUCTIONS[f"lift_{_c}_block_slider"] = f"lift the {_c} block from the sliding cabinet"
    VAL_INSTRUCTIONS[f"lift_{_c}_block_drawer"] = f"Take the {_c} block from the drawer"

_TRAIN_FIXED: dict[str, list[str]] = {
    "move_slider_left": [
        "slide the door to the left",
        "move the sliding door to the left",
        "push the door of the cabinet to the left",
        "shift the sliding door left",
        "move the door all the way to the left",
        "slide the cabinet door towards the left",
    ],
    "move_slider_right": [
        "slide the door to the right",
        "move the sliding door to the right",
        "push the door of the cabinet to the right",
        "shift the sliding door right",
        "move the door all the way to the right",
        "slide the cabinet door towards the right",
    ],
    "open_drawer": [
        "open the drawer",
        "pull the drawer open",
        "grasp the drawer handle and pull it out",
        "slide the drawer out",
        "pull out the drawer",
        "open the drawer under the table",
    ],
    "close_drawer": [
        "close the drawer",
        "push the drawer shut",
        "slide the drawer back in",
        "push the drawer closed",
        "shut the drawer",
        "close the drawer under the table",
    ],
    "place_in_slider": [
        "put the block into the sliding cabinet",
        "place the block in the cabinet",
        "put the grasped object on the cabinet shelf",
        "store the block in the cabinet",
        "drop the block into the open side of the cabinet",
        "place the object you hold in the sliding cabinet",
    ],
    "place_in_drawer": [
        "put the block into the drawer",
        "place the grasped block in the drawer",
        "drop the object into the drawer",
        "store the block you are holding in the drawer",
        "put the object in the open drawer",
        "place the block inside the drawer",
    ],
    "push_into_drawer": [
        "push the block into the drawer",
        "move the block from the table into the drawer",
        "get the block on the table into the drawer",
        "put the block from the table in the drawer",
        "sweep the block off the table into the drawer",
        "make the block end up in the drawer",
    ],
    "stack_block": [
        "stack the block on top of the other one",
        "put the grasped block on top of the other block",
        "place the block onto another block",
        "build a tower with the block you hold",
        "stack the blocks",
        "set the block down on the other block",
    ],
    "unstack_block": [
        "take the top block off the stack",
        "unstack the blocks",
        "take off the stacked block",
        "lift the upper block off the other block",
        "remove the top block from the tower",
        "separate the stacked blocks",
    ],
    "turn_on_lightbulb": [
        "turn on the light bulb",
        "switch the yellow light on",
        "move the switch to turn the bulb on",
        "slide the switch so the lamp turns on",
        "turn the yellow lamp on",
        "toggle the switch to light the bulb",
    ],
    "turn_off_lightbulb": [
        "turn off the light bulb",
        "switch the yellow light off",
        "move the switch to turn the bulb off",
        "slide the switch so the lamp turns off",
        "turn the yellow lamp off",
        "toggle the switch to darken the bulb",
    ],
    "turn_on_led": [
        "turn on the led",
        "push the button to switch on the green light",
        "press the red button to turn the led on",
        "switch on the green lamp",
        "turn the green light on",
        "push down the button so the led lights up",
    ],
    "turn_off_led": [
        "turn off the led",
        "push the button to switch off the green light",
        "press the red button to turn the led off",
        "switch off the green lamp",
        "turn the green light off",
        "push down the button so the led goes dark",
    ],
}


def _block_phrases(c: str) -> dict[str, list[str]]:
    return {
        f"rotate_{c}_block_right": [
            f"rotate the {c} block to the right",
            f"turn the {c} block clockwise",
            f"grasp the {c} block and turn it right",
            f"twist the {c} block to the right",
            f"rotate the {c} block clockwise",
            f"pick up the {c} block and rotate it right",
        ],
        f"rotate_{c}_block_left": [
            f"rotate the {c} block to the left",
            f"turn the {c} block counterclockwise",
            f"grasp the {c} block and turn it left",
            f"twist the {c} block to the left",
            f"rotate the {c} block counterclockwise",
            f"pick up the {c} block and rotate it left",
        ],
        f"push_{c}_block_right": [
            f"push the {c} block to the right",
            f"slide the {c} block right",
            f"move the {c} block to the right",
            f"nudge the {c} block towards the right",
            f"shove the {c} block right",
            f"push the {c} block towards the right side",
        ],
        f"push_{c}_block_left": [
            f"push the {c} block to the left",
            f"slide the {c} block left",
            f"move the {c} block to the left",
            f"nudge the {c} block towards the left",
            f"shove the {c} block left",
            f"push the {c} block towards the left side",
        ],
        f"lift_{c}_block_table": [
            f"pick up the {c} block",
            f"lift the {c} block from the table",
            f"grab the {c} block and lift it",
            f"take the {c} block off the table",
            f"raise the {c} block",
            f"pick the {c} block up from the table",
        ],
        f"lift_{c}_block_slider": [
            f"pick up the {c} block from the cabinet",
            f"take the {c} block out of the sliding cabinet",
            f"grasp the {c} block on the shelf and lift it",
            f"lift the {c} block off the cabinet shelf",
            f"grab the {c} block in the cabinet",
            f"pick the {c} block up from the sliding cabinet",
        ],
        f"lift_{c}_block_drawer": [
            f"pick up the {c} block from the drawer",
            f"take the {c} block out of the drawer",
            f"grasp the {c} block in the drawer and lift it",
            f"lift the {c} block out of the drawer",
            f"grab the {c} block lying in the drawer",
            f"pick the {c} block up from the drawer",
        ],
    }


TRAIN_INSTRUCTIONS: dict[str, list[str]] = dict(_TRAIN_FIXED)
for _c in ("red", "blue", "pink"):
    TRAIN_INSTRUCTIONS.update(_block_phrases(_c))
TRAIN_INSTRUCTIONS = {t: TRAIN_INSTRUCTIONS[t] for t in TASK_NAMES}  # task-id order


def task_for_instruction(instruction: str) -> str | None:
    """The task an instruction names (validation or training phrasing; None if unknown).

    The privileged state baseline reads the task this way at evaluation time; every phrasing is
    unique to one task, which a test pins.
    """
    text = instruction.strip().lower()
    for task, val in VAL_INSTRUCTIONS.items():
        if val.lower() == text:
            return task
    for task, phrases in TRAIN_INSTRUCTIONS.items():
        if any(p.lower() == text for p in phrases):
            return task
    return text if text in TRAIN_INSTRUCTIONS else None


TASK_INPUTS = frozenset({"task", "target_offset"})
"""The policy lowdim inputs read from the task one-hot (the language window's task in training, this
module's lookup of the instruction in the closed loop)."""


def task_one_hot(task: str) -> np.ndarray:
    """One-hot over the 34 CALVIN tasks in `TASK_NAMES` order (zeros for an unknown or empty task):
    the policy's privileged ``task`` lowdim input, in training (from the language window's task)."""
    v = np.zeros(len(TASK_NAMES), np.float32)
    if task in TASK_NAMES:
        v[TASK_NAMES.index(task)] = 1.0
    return v


def instruction_one_hot(instruction: str) -> np.ndarray:
    """The ``task`` lowdim input at evaluation time: the one-hot of the task the instruction names
    (what ``GevrmPolicy`` gets as ``task_vector``, so the closed loop builds what training saw)."""
    return task_one_hot(task_for_instruction(instruction) or "")
