"""Symbolic scene state and the tasks that make sense next, for long-horizon play collection.

`symbolic_state` reads the env the way CALVIN's symbolic task model describes a scene (docs/calvin.md §2.3:
slider left/right, drawer open/closed, lights, and where each block is: table, slider_left,
slider_right, drawer, grasped, stacked_top/stacked_bottom). `feasible_tasks` lists the tasks whose
CALVIN precondition holds there and that our scripted expert can carry out from that geometry.
"""

from __future__ import annotations

import numpy as np

from gevrm_cli.sim import scene as sc
from gevrm_cli.sim.env import TabletopEnv
from gevrm_cli.task_table import TASK_NAMES

COLORS = ("red", "blue", "pink")


def symbolic_state(env: TabletopEnv) -> dict:
    """CALVIN-style symbolic state of the env (block places as in docs/calvin.md §2.3, or "unknown")."""
    p, lay = env.p, env.layout
    links = env.table_links
    state: dict = {
        "slider": "left" if env.joint_value("base__slide") > sc.SLIDER_LEFT_VALUE / 2 else "right",
        "drawer": "open" if env.joint_value("base__drawer") > sc.DRAWER_OPEN_VALUE / 2 else "closed",
        "led": env.lights["led"],
        "lightbulb": env.lights["lightbulb"],
    }
    uids = {uid: name for name, uid in env.blocks.items()}
    grasped = 0
    for c in COLORS:
        uid = env.blocks[f"block_{c}"]
        contacts = p.getContactPoints(bodyA=uid)
        bodies = {k[2] for k in contacts}
        pairs = {(k[2], k[4]) for k in contacts}
        pos = p.getBasePositionAndOrientation(uid)[0]
        if bodies == {env.robot}:
            where, grasped = "grasped", 1
        elif (env.table, links["drawer_link"]) in pairs:
            where = "drawer"
        elif (env.table, links["plank_link"]) in pairs:
            where = "slider_left" if pos[0] < lay.cabinet_x else "slider_right"
        elif bodies & set(uids) and not bodies - set(uids) - {env.robot}:
            where = "stacked_top"
        elif (env.table, -1) in pairs:
            below = [
                o for o in bodies & set(uids) if p.getBasePositionAndOrientation(o)[0][2] > pos[2] + 0.02
            ]
            where = "stacked_bottom" if below else "table"
        else:
            where = "unknown"
        state[f"{c}_block"] = where
    state["grasped"] = grasped
    return state


def _push_clear(env: TabletopEnv, c: str, direction: float) -> bool:
    """A sideways push of block ``c`` stays on the desk, in reach, and clear of blocks and the button."""
    pos = np.array(env.p.getBasePositionAndOrientation(env.blocks[f"block_{c}"])[0])
    x_end = pos[0] + direction * 0.15
    if not -0.30 < x_end < 0.36:
        return False
    lo, hi = sorted((pos[0] - direction * 0.07, x_end + direction * 0.04))
    obstacles = [
        np.array(env.p.getBasePositionAndOrientation(u)[0])
        for n, u in env.blocks.items()
        if n != f"block_{c}"
    ]
    obstacles.append(np.array([env.layout.button_x, sc.BUTTON_Y, 0]))
    return all(not (lo < o[0] < hi and abs(o[1] - pos[1]) < 0.08) for o in obstacles)


def feasible_tasks(env: TabletopEnv, state: dict | None = None) -> list[str]:
    """Tasks whose CALVIN precondition holds in the current state (in `TASK_NAMES` order)."""
    s = symbolic_state(env) if state is None else state
    out: list[str] = []
    holding = s["grasped"] == 1
    on_table = [c for c in COLORS if s[f"{c}_block"] == "table"]
    for c in COLORS:
        if not holding and s[f"{c}_block"] == "table":
            out += [f"rotate_{c}_block_right", f"rotate_{c}_block_left"]
            out += [
                f"push_{c}_block_{d}"
                for d, sign in (("right", 1.0), ("left", -1.0))
                if _push_clear(env, c, sign)
            ]
    if not holding:
        out.append("move_slider_left" if s["slider"] == "right" else "move_slider_right")
        out.append("open_drawer" if s["drawer"] == "closed" else "close_drawer")
        for c in COLORS:
            where = s[f"{c}_block"]
            if where == "table":
                out.append(f"lift_{c}_block_table")
            if (where, s["slider"]) in (("slider_left", "right"), ("slider_right", "left")):
                out.append(f"lift_{c}_block_slider")
            if where == "drawer" and s["drawer"] == "open":
                out.append(f"lift_{c}_block_drawer")
        if any(s[f"{c}_block"] == "stacked_top" for c in COLORS):
            out.append("unstack_block")
        out.append("turn_on_lightbulb" if s["lightbulb"] == 0 else "turn_off_lightbulb")
        out.append("turn_on_led" if s["led"] == 0 else "turn_off_led")
        if s["drawer"] == "open" and on_table:
            out.append("push_into_drawer")
    else:
        out.append("place_in_slider")
        if s["drawer"] == "open":
            out.append("place_in_drawer")
        if on_table:
            out.append("stack_block")
    order = {t: i for i, t in enumerate(TASK_NAMES)}
    return sorted(set(out), key=order.__getitem__)
