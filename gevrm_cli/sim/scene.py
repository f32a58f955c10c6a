"""Scene layouts A-D of the embedded CALVIN-like tabletop and the URDFs generated for them.

All geometry is produced here from primitive boxes/cylinders (no CALVIN assets): a desk whose top
surface is at z = 0.44, a sliding-door cabinet on the back of the desk (shelf = ``plank_link``), a
drawer under the front edge (``drawer_link``), a push button (toggles the green LED) and a sliding
switch (level-triggers the yellow light bulb), plus three blocks (red, blue, pink). The four scenes
differ the way CALVIN's do (docs/calvin.md §3.7): desk colour/texture, the x positions of cabinet, drawer,
button and switch, block sizes and the table slots the blocks are put on.

`state_for_initial_condition` maps CALVIN's symbolic initial conditions (docs/calvin.md §2.4) to
``(robot_obs, scene_obs)`` for a scene, with CALVIN's yaw distribution.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCENES = ("A", "B", "C", "D")
BLOCKS = ("block_red", "block_blue", "block_pink")
BLOCK_RGBA = {
    "block_red": (1.0, 0.0, 0.0, 1.0),
    "block_blue": (0.0, 0.0, 1.0, 1.0),
    "block_pink": (1.0, 0.0, 1.0, 1.0),
}
# docs/calvin.md §3.7: block sizes after CALVIN's 0.8 global scaling (x, y, z full extents).
BLOCK_SIZES = {"small": (0.04, 0.04, 0.04), "middle": (0.056, 0.04, 0.04), "big": (0.08, 0.04, 0.04)}

TABLE_Z = 0.44  # desk top surface
PLANK_Z = 0.46  # cabinet shelf surface (raised 2 cm, so shelf blocks touch plank_link only)
DRAWER_FLOOR_Z = 0.30  # drawer floor surface
DESK_X = (-0.55, 0.55)
DESK_Y = (-0.20, 0.22)
CAB_Y = (0.02, 0.21)  # cabinet interior depth
CAB_HALF = 0.31  # cabinet half width
COMPARTMENT_DX = 0.155  # left/right compartment centres at cabinet_x -/+ this
SLOT_Y = 0.11  # compartment block y
DOOR_Y = (0.0, 0.015)
DOOR_HANDLE_Y = -0.05  # front of the vertical door handle
DOOR_H = 0.14  # door panel height above the shelf
DRAWER_FACE_Y = -0.24  # closed drawer front face
DRAWER_HANDLE_Y = -0.285  # closed drawer handle bar centre
DRAWER_HANDLE_Z = 0.355
BUTTON_Y = -0.12
SWITCH_Y = -0.03
SWITCH_KNOB = (0.03, 0.03, 0.05)

SLIDER_RANGE = 0.30
DRAWER_RANGE = 0.22
BUTTON_RANGE = 0.02
SWITCH_RANGE = 0.09
# Values CALVIN's initial conditions use (docs/calvin.md §2.4).
SLIDER_LEFT_VALUE = 0.28
DRAWER_OPEN_VALUE = 0.22
SWITCH_ON_VALUE = 0.088

ROBOT_BASE = (-0.34, -0.46, 0.24)
# docs/calvin.md §2.4: the fixed robot state of every evaluation chain.
DEFAULT_ROBOT_OBS = np.array(
    [0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
     -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, 1.0]
)  # fmt: skip


@dataclass(frozen=True)
class SceneLayout:
    """Where everything sits in one scene (world frame, metres)."""

    name: str
    table_rgb: tuple[float, float, float]
    texture: str  # "stripes" | "checker" | "noise" | "plain"
    cabinet_x: float
    drawer_x: float
    button_x: float
    switch_x: float
    block_size: dict[str, str]
    table_slots: tuple[tuple[float, float], tuple[float, float]]
    table_area: tuple[tuple[float, float], tuple[float, float]] = ((-0.05, -0.15), (0.30, -0.05))
    extra: dict = field(default_factory=dict)

    @property
    def switch_dir(self) -> float:
        """+1 when the switch turns on by moving in +x (towards the cabinet)."""
        return 1.0 if self.cabinet_x > self.switch_x else -1.0

    def slider_pos(self, side: str) -> tuple[float, float, float]:
        dx = -COMPARTMENT_DX if side == "left" else COMPARTMENT_DX
        return (self.cabinet_x + dx, SLOT_Y, PLANK_Z + 0.02 - 1e-5)

    def block_dims(self, block: str) -> tuple[float, float, float]:
        return BLOCK_SIZES[self.block_size[block]]

    def led_xy(self) -> tuple[float, float]:
        lo, hi = self.cabinet_x - CAB_HALF + 0.05, self.cabinet_x + CAB_HALF - 0.05
        return (float(np.clip(self.button_x, lo, hi)), CAB_Y[1])

    def light_xy(self) -> tuple[float, float]:
        side = -1.0 if self.switch_x < self.cabinet_x else 1.0
        return (self.cabinet_x + side * (CAB_HALF - 0.06), CAB_Y[1])


LAYOUTS: dict[str, SceneLayout] = {
    "A": SceneLayout(
        "A", (0.62, 0.45, 0.30), "stripes", cabinet_x=-0.085, drawer_x=0.10, button_x=-0.28, switch_x=0.28,
        block_size={"block_red": "middle", "block_blue": "big", "block_pink": "small"},
        table_slots=((-0.05, -0.11), (0.15, -0.12)), table_area=((-0.17, -0.15), (0.25, -0.05)),
    ),
    "B": SceneLayout(
        "B", (0.35, 0.22, 0.14), "stripes", cabinet_x=0.0, drawer_x=0.18, button_x=0.25, switch_x=-0.40,
        block_size={"block_red": "small", "block_blue": "big", "block_pink": "middle"},
        table_slots=((-0.15, -0.11), (0.05, -0.12)), table_area=((-0.22, -0.15), (0.15, -0.05)),
    ),
    "C": SceneLayout(
        "C", (0.55, 0.55, 0.58), "checker", cabinet_x=-0.03, drawer_x=0.10, button_x=-0.12, switch_x=-0.40,
        block_size={"block_red": "big", "block_blue": "small", "block_pink": "middle"},
        table_slots=((0.02, -0.10), (0.20, -0.12)), table_area=((-0.03, -0.15), (0.28, -0.05)),
    ),
    "D": SceneLayout(
        "D", (0.80, 0.76, 0.68), "noise", cabinet_x=-0.085, drawer_x=0.18, button_x=-0.12, switch_x=0.28,
        block_size={"block_red": "middle", "block_blue": "small", "block_pink": "big"},
        table_slots=((0.05, -0.12), (0.23, -0.12)),
    ),
}  # fmt: skip


def get_layout(scene: str) -> SceneLayout:
    """The layout of scene ``"A"``..``"D"``; a ValueError names a bad scene."""
    key = scene.upper().removeprefix("CALVIN_SCENE_")
    if key not in LAYOUTS:
        raise ValueError(f"scene={scene!r}: expected one of {', '.join(SCENES)}")
    return LAYOUTS[key]


# ---------------------------------------------------------------- initial conditions (docs/calvin.md §2.4)


def state_for_initial_condition(
    scene: str, condition: dict, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Map a CALVIN initial condition dict to ``(robot_obs (15,), scene_obs (24,))`` for ``scene``.

    ``condition`` has CALVIN's keys (led, lightbulb, slider, drawer, red_block, blue_block,
    pink_block, grasped). Block slots follow CALVIN's rule: red gets table slot 0, blue slot 1 if red is
    on the table else slot 0, pink slot 1; the two slots are shuffled and the three yaws drawn from
    uniform(pi/2 - pi/8, pi/2 + pi/8) in the order red, blue, pink. ``rng`` supplies that randomness;
    ``None`` reproduces CALVIN's own seeding (pyhash FNV-1 of ``str(condition.values())`` into numpy's
    legacy RNG), so chains of `gevrm eval` are deterministic.
    """
    lay = get_layout(scene)
    for key in ("led", "lightbulb", "slider", "drawer", "red_block", "blue_block", "pink_block"):
        if key not in condition:
            raise ValueError(f"initial condition is missing {key!r}: {condition}")
    robot_obs = DEFAULT_ROBOT_OBS.copy()
    scene_obs = np.zeros(24)
    scene_obs[0] = SLIDER_LEFT_VALUE if condition["slider"] == "left" else 0.0
    scene_obs[1] = DRAWER_OPEN_VALUE if condition["drawer"] == "open" else 0.0
    scene_obs[3] = SWITCH_ON_VALUE if condition["lightbulb"] == 1 else 0.0
    scene_obs[4] = float(condition["lightbulb"])
    scene_obs[5] = float(condition["led"])
    slots = [list(lay.table_slots[0]), list(lay.table_slots[1])]
    if rng is None:
        legacy = np.random.RandomState(fnv1_32(str(condition.values())))
        legacy.shuffle(slots)
        yaws = [legacy.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8) for _ in range(3)]
    else:
        if rng.random() < 0.5:
            slots.reverse()
        yaws = list(rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8, size=3))
    for i, name in enumerate(("red_block", "blue_block", "pink_block")):
        where = condition[name]
        if where == "table":
            if name == "red_block":
                xy = slots[0]
            elif name == "blue_block":
                xy = slots[1] if condition["red_block"] == "table" else slots[0]
            else:
                xy = slots[1]
            pos = (xy[0], xy[1], TABLE_Z + 0.02 - 1e-5)  # CALVIN: 0.45999, a hair into the surface
        elif where in ("slider_left", "slider_right"):
            pos = lay.slider_pos(where.removeprefix("slider_"))
        else:
            raise ValueError(
                f"initial condition {name}={where!r}: expected table, slider_left or slider_right"
            )
        scene_obs[6 + 6 * i : 9 + 6 * i] = pos
        scene_obs[11 + 6 * i] = yaws[i]
    return robot_obs, scene_obs


def fnv1_32(text: str) -> int:
    """pyhash's ``fnv1_32()(text)``: FNV-1 from 0 over UTF-16-LE bytes (docs/calvin.md §2.4)."""
    h = 0
    for byte in text.encode("utf-16-le"):
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


# ---------------------------------------------------------------- URDF generation


def _box(size, xyz, rgba=None, collide=True) -> str:
    s = " ".join(f"{v:.4f}" for v in size)
    o = " ".join(f"{v:.4f}" for v in xyz)
    out = f'<visual><origin xyz="{o}"/><geometry><box size="{s}"/></geometry>'
    if rgba is not None:
        out += f'<material name="m{abs(hash(tuple(rgba))) % 10**6}"><color rgba="{" ".join(map(str, rgba))}"/></material>'
    out += "</visual>"
    if collide:
        out += f'<collision><origin xyz="{o}"/><geometry><box size="{s}"/></geometry></collision>'
    return out


def _cyl(radius, length, xyz, rgba, collide=True) -> str:
    o = " ".join(f"{v:.4f}" for v in xyz)
    g = f'<geometry><cylinder radius="{radius}" length="{length}"/></geometry>'
    out = (
        f'<visual><origin xyz="{o}"/>{g}<material name="c{abs(hash(tuple(rgba))) % 10**6}">'
        f'<color rgba="{" ".join(map(str, rgba))}"/></material></visual>'
    )
    if collide:
        out += f'<collision><origin xyz="{o}"/>{g}</collision>'
    return out


def _inertial(mass=0.1) -> str:
    return f'<inertial><mass value="{mass}"/><inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial>'


def _link(name, body, mass=0.1) -> str:
    return f'<link name="{name}">{_inertial(mass)}{body}</link>'


def _joint(name, kind, child, xyz, axis=(1, 0, 0), limit=None) -> str:
    o = " ".join(f"{v:.4f}" for v in xyz)
    a = " ".join(str(v) for v in axis)
    lim = f'<limit lower="0" upper="{limit}" effort="100" velocity="1"/>' if limit is not None else ""
    return (
        f'<joint name="{name}" type="{kind}"><parent link="base_link"/><child link="{child}"/>'
        f'<origin xyz="{o}"/><axis xyz="{a}"/>{lim}</joint>'
    )


WOOD = (0.55, 0.40, 0.28, 1)
WHITE = (0.92, 0.92, 0.90, 1)
GREY = (0.45, 0.45, 0.47, 1)
HANDLE = (0.20, 0.20, 0.22, 1)


def table_urdf(lay: SceneLayout) -> str:
    """URDF text of the desk for ``lay`` (links named like CALVIN's table, docs/calvin.md §2.5)."""
    x0, x1 = DESK_X
    y0, y1 = DESK_Y
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    top = _box((x1 - x0, y1 - y0, 0.04), (cx, cy, TABLE_Z - 0.02), (1, 1, 1, 1))
    legs = "".join(
        _box((0.05, 0.05, TABLE_Z - 0.04), (lx, ly, (TABLE_Z - 0.04) / 2), GREY)
        for lx in (x0 + 0.04, x1 - 0.04)
        for ly in (y0 + 0.04, y1 - 0.04)
    )
    # fixed furniture housings drawn on base_link: button ring, switch track
    button_ring = _cyl(0.035, 0.01, (lay.button_x, BUTTON_Y, TABLE_Z + 0.005), GREY, collide=False)
    track_x = lay.switch_x + lay.switch_dir * SWITCH_RANGE / 2
    track = _box(
        (SWITCH_RANGE + 0.06, 0.04, 0.006), (track_x, SWITCH_Y, TABLE_Z + 0.003), GREY, collide=False
    )
    base = f'<link name="base_link">{_inertial(0)}{top}{legs}{button_ring}{track}</link>'

    k = lay.cabinet_x
    wall_h = 0.24
    side_h = 0.10  # low side walls: the hand (0.2 m along the finger axis) must fit over them
    cab = (
        _box(
            (0.02, CAB_Y[1] - CAB_Y[0], side_h),
            (k - CAB_HALF, (CAB_Y[0] + CAB_Y[1]) / 2, PLANK_Z + side_h / 2),
            WOOD,
        )
        + _box(
            (0.02, CAB_Y[1] - CAB_Y[0], side_h),
            (k + CAB_HALF, (CAB_Y[0] + CAB_Y[1]) / 2, PLANK_Z + side_h / 2),
            WOOD,
        )
        + _box((2 * CAB_HALF + 0.02, 0.02, wall_h), (k, CAB_Y[1], PLANK_Z + wall_h / 2), WOOD)
        + _box((2 * CAB_HALF + 0.02, 0.03, 0.02), (k, CAB_Y[1] + 0.005, PLANK_Z + wall_h + 0.01), WOOD)
    )
    plank = _box(
        (2 * CAB_HALF, CAB_Y[1] - CAB_Y[0], 0.02), (k, (CAB_Y[0] + CAB_Y[1]) / 2, PLANK_Z - 0.01), WOOD
    )

    # sliding door: panel in front of the right compartment at 0, moves -x (left) as the joint grows
    door = _box((0.30, DOOR_Y[1] - DOOR_Y[0], DOOR_H), (0, 0, DOOR_H / 2), WOOD) + _box(
        (0.016, -DOOR_HANDLE_Y, 0.08), (0, DOOR_HANDLE_Y / 2, 0.08), HANDLE
    )
    door_origin = (k + COMPARTMENT_DX, (DOOR_Y[0] + DOOR_Y[1]) / 2, PLANK_Z)

    # drawer: open box under the desk front; frame origin = front face centre at floor height
    dw, dd, dh = 0.26, 0.22, 0.08
    drawer = (
        _box((dw, dd, 0.01), (0, dd / 2, -0.005), WHITE)
        + _box((dw, 0.02, dh + 0.02), (0, 0.01, dh / 2), WHITE)  # front panel
        + _box((dw, 0.01, dh), (0, dd - 0.005, dh / 2), WHITE)
        + _box((0.01, dd, dh), (-dw / 2 + 0.005, dd / 2, dh / 2), WHITE)
        + _box((0.01, dd, dh), (dw / 2 - 0.005, dd / 2, dh / 2), WHITE)
        + _box(
            (0.13, 0.012, 0.012),
            (0, DRAWER_HANDLE_Y - DRAWER_FACE_Y, DRAWER_HANDLE_Z - DRAWER_FLOOR_Z),
            HANDLE,
        )
        + "".join(
            _box((0.012, 0.045, 0.012), (sx, -0.0225, DRAWER_HANDLE_Z - DRAWER_FLOOR_Z), HANDLE)
            for sx in (-0.058, 0.058)
        )
    )
    drawer_origin = (lay.drawer_x, DRAWER_FACE_Y, DRAWER_FLOOR_Z)

    button = _cyl(0.025, 0.02, (0, 0, 0.0), (0.85, 0.1, 0.1, 1))
    button_origin = (lay.button_x, BUTTON_Y, TABLE_Z + 0.02)
    knob = _box(SWITCH_KNOB, (0, 0, SWITCH_KNOB[2] / 2), (0.9, 0.9, 0.2, 1))
    switch_origin = (lay.switch_x, SWITCH_Y, TABLE_Z + 0.006)
    led = _box((0.04, 0.03, 0.02), (0, 0, 0), (1, 1, 1, 1), collide=False)
    light = '<visual><geometry><sphere radius="0.025"/></geometry><material name="bulb"><color rgba="1 1 1 1"/></material></visual>'
    ltop = PLANK_Z + wall_h + 0.03
    s = lay.switch_dir
    parts = [
        '<?xml version="1.0"?><robot name="table">',
        base,
        _link("slide_link", door, 0.5),
        _link("drawer_link", drawer, 0.5),
        _link("button_link", button, 0.05),
        _link("switch_link", knob, 0.05),
        _link("led_link", led, 0.01),
        _link("light_link", light, 0.01),
        _link("plank_link", plank, 0.5),
        _link("cabinet_link", cab, 0.5),
        _joint("base__slide", "prismatic", "slide_link", door_origin, (-1, 0, 0), SLIDER_RANGE),
        _joint("base__drawer", "prismatic", "drawer_link", drawer_origin, (0, -1, 0), DRAWER_RANGE),
        _joint("base__button", "prismatic", "button_link", button_origin, (0, 0, -1), BUTTON_RANGE),
        _joint("base__switch", "prismatic", "switch_link", switch_origin, (s, 0, 0), SWITCH_RANGE),
        _joint("base__led", "fixed", "led_link", (*lay.led_xy(), ltop)),
        _joint("base__light", "fixed", "light_link", (*lay.light_xy(), ltop + 0.01)),
        _joint("base__plank", "fixed", "plank_link", (0, 0, 0)),
        _joint("base__cabinet", "fixed", "cabinet_link", (0, 0, 0)),
        "</robot>",
    ]
    # one element per line: pybullet's XML reader fails on very long lines
    return "".join(parts).replace("><", ">\n<")


def table_texture(lay: SceneLayout, size: int = 128) -> np.ndarray:
    """An RGB uint8 texture for the desk top: the scene's colour with its pattern."""
    rng = np.random.default_rng(ord(lay.name))
    base = np.array(lay.table_rgb) * 255.0
    yy, xx = np.mgrid[0:size, 0:size]
    if lay.texture == "stripes":
        f = 0.85 + 0.15 * np.sin(xx / 3.0 + 2 * np.sin(yy / 17.0))
    elif lay.texture == "checker":
        f = np.where(((xx // 16) + (yy // 16)) % 2 == 0, 1.0, 0.8)
    elif lay.texture == "noise":
        f = 0.92 + 0.08 * rng.random((size, size))
    else:
        f = np.ones((size, size))
    img = np.clip(base[None, None, :] * f[..., None], 0, 255).astype(np.uint8)
    return img


def panda_urdf(data_path: str, detailed: bool = False) -> str:
    """pybullet_data's Panda with longer fingertips and CALVIN's extra links.

    Link order matches CALVIN's panda_longer_finger (docs/calvin.md §3.6): 9 left finger, 10 left tip,
    11 right finger, 12 right tip, 13 grasptarget, 14 gripper_cam, 15 tcp (0.14 m along the hand z).
    ``detailed=False`` draws the arm with its collision meshes (3.5k instead of ~100k triangles): the
    TinyRenderer cost of a frame drops about 3x and the arm still looks like a Panda.
    """
    text = Path(data_path, "franka_panda", "panda.urdf").read_text()
    if not detailed:
        text = text.replace("package://meshes/visual/", "package://meshes/collision/")
    text = text.replace("package://meshes", os.path.join(data_path, "franka_panda", "meshes"))
    tip_contact = (
        '<contact><lateral_friction value="1.0"/><spinning_friction value="0.1"/>'
        '<stiffness value="30000.0"/><damping value="1000.0"/></contact>'
    )

    def tip(name: str, parent: str, sign: float) -> str:
        y = sign * 0.006
        box = '<geometry><box size="0.018 0.012 0.04"/></geometry>'
        return (
            f'<link name="{name}">{tip_contact}{_inertial(0.02)}<visual><origin xyz="0 {y} 0.065"/>{box}'
            f'<material name="panda_white"/></visual><collision><origin xyz="0 {y} 0.065"/>{box}</collision></link>'
            f'<joint name="{name}_joint" type="fixed"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="0 0 0"/></joint>'
        )

    finger1_end = text.index("</joint>", text.index('<joint name="panda_finger_joint1"')) + len("</joint>")
    text = text[:finger1_end] + tip("panda_lefttip", "panda_leftfinger", 1.0) + text[finger1_end:]
    finger2_end = text.index("</joint>", text.index('<joint name="panda_finger_joint2"')) + len("</joint>")
    text = text[:finger2_end] + tip("panda_righttip", "panda_rightfinger", -1.0) + text[finger2_end:]
    extra = (
        f'<link name="gripper_cam">{_inertial(0.0)}</link>'
        '<joint name="gripper_cam_joint" type="fixed"><parent link="panda_hand"/><child link="gripper_cam"/>'
        '<origin xyz="-0.1 0 0" rpy="1.3 0 -1.57"/></joint>'
        f'<link name="tcp">{_inertial(0.0)}</link>'
        '<joint name="tcp_joint" type="fixed"><parent link="panda_hand"/><child link="tcp"/>'
        '<origin xyz="0 0 0.14"/></joint>'
    )
    return text.replace("</robot>", extra + "</robot>")


# CALVIN's symbolic initial-condition space (docs/calvin.md §2.2). Key order matters twice:
# itertools.product enumerates in it, and CALVIN's FNV seed hashes str(dict.values()).
POSSIBLE_CONDITIONS: dict[str, list] = {
    "led": [0, 1],
    "lightbulb": [0, 1],
    "slider": ["right", "left"],
    "drawer": ["closed", "open"],
    "red_block": ["table", "slider_right", "slider_left"],
    "blue_block": ["table", "slider_right", "slider_left"],
    "pink_block": ["table", "slider_right", "slider_left"],
    "grasped": [0],
}


def calvin_initial_states() -> list[dict]:
    """CALVIN's 192 symbolic initial states in its enumeration order: one or two blocks on the
    table, at most one in each half of the sliding cabinet."""
    keys = list(POSSIBLE_CONDITIONS)
    return [
        dict(zip(keys, vals))
        for vals in itertools.product(*POSSIBLE_CONDITIONS.values())
        if vals.count("table") in (1, 2) and vals.count("slider_right") < 2 and vals.count("slider_left") < 2
    ]
