"""Scene-level perturbations of the builtin env: what an image filter cannot do (The Colosseum's factors).

Five kinds, each with severities 1-5 (``paper`` means level 3: the paper has no scene perturbations),
drawn once per chain from the chain's seed and applied to the `TabletopEnv` before the chain's reset,
so every frame of the chain (both cameras, the video, the rerun view) shows the changed world:

| level | camera (static camera) | lighting | desk | blocks | distractors |
|---|---|---|---|---|---|
| 1 | orbit ±2°, tilt ±1°, roll ±1°, look-at moved 1 cm | light turned 10°, intensity ×/÷1.1 | tint 15 % | hue ±10° | 1 |
| 2 | ±4°, ±2°, ±2°, 2 cm | 20°, ×/÷1.2 | tint 30 % | hue ±20° | 2 |
| 3 | ±6°, ±3°, ±3°, 3 cm | 35°, ×/÷1.35 | tint 45 % + another scene's texture | hue ±35° | 3 |
| 4 | ±9°, ±4.5°, ±4.5°, 4.5 cm | 50°, ×/÷1.5 | tint 60 % + texture | hue ±50° | 4 |
| 5 | ±12°, ±6°, ±6°, 6 cm | 70°, ×/÷1.75 | tint 80 % + texture | colours swapped among the blocks | 6 |

* camera: the static camera's eye orbits the look-at point about the vertical (orbit) and the
  horizontal (tilt) axis, rolls about its viewing axis, and the look-at point moves on the desk in a
  random direction; signs are random.
* lighting: pybullet's default directional light (from (-50, 30, 100)) turned by the angle in a random
  direction; its ambient and diffuse coefficients (0.6, 0.35) multiplied or divided by the factor.
* desk: the desk top's colour is multiplied by ``(1 - a) + a * c`` for a random colour ``c``; from
  level 3 its texture is swapped for another scene's (A-D) pattern and colour as well.
* blocks: each block's hue turns by the angle with a random sign; level 5 gives each block another
  block's colour (the instruction still names the block by its true colour: a worst case).
* distractors: visual-only boxes, spheres and cylinders (2-5 cm, random colours) on the desk, at least
  7 cm from every block and the button; they have no collision shape, so neither the physics nor the
  oracle sees them.

Not available with ``--env calvin`` (the evaluator refuses them there; use the image perturbations).
"""

from __future__ import annotations

import colorsys
import math
from pathlib import Path
from typing import Any

import numpy as np

SCENE_PERTURBATIONS = ("camera", "lighting", "desk", "blocks", "distractors")
PAPER_EQUIVALENT = 3  # --severity paper: the paper has none of these; use the middle level
LEVELS: dict[str, tuple[Any, ...]] = {
    "camera": (  # (orbit deg, tilt deg, roll deg, look-at shift m)
        (2.0, 1.0, 1.0, 0.01), (4.0, 2.0, 2.0, 0.02), (6.0, 3.0, 3.0, 0.03),
        (9.0, 4.5, 4.5, 0.045), (12.0, 6.0, 6.0, 0.06),
    ),
    "lighting": ((10.0, 1.1), (20.0, 1.2), (35.0, 1.35), (50.0, 1.5), (70.0, 1.75)),  # (turn deg, factor)
    "desk": ((0.15, False), (0.3, False), (0.45, True), (0.6, True), (0.8, True)),  # (tint, texture swap)
    "blocks": (10.0, 20.0, 35.0, 50.0, "swap"),  # hue degrees
    "distractors": (1, 2, 3, 4, 6),  # how many
}  # fmt: skip
AMBIENT, DIFFUSE = 0.6, 0.35
# pybullet's TinyRenderer light when getCameraImage is given none (z up). Light arguments are sticky
# per physics client, so restore passes these explicitly: the same pixels as never perturbing.
DEFAULT_LIGHT = {
    "lightDirection": (-50.0, 30.0, 100.0), "lightColor": (1.0, 1.0, 1.0), "lightDistance": 2.0,
    "lightAmbientCoeff": AMBIENT, "lightDiffuseCoeff": DIFFUSE, "lightSpecularCoeff": 0.05,
}  # fmt: skip
DESK_BOUNDS = ((-0.45, -0.17), (0.45, 0.0))  # the free front part of the desk top (x, y)


def level_of(severity: int | str) -> int:
    return PAPER_EQUIVALENT if severity == "paper" else int(severity)


def _rotate(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about the unit ``axis``."""
    a = math.radians(deg)
    k = axis / np.linalg.norm(axis)
    return v * math.cos(a) + np.cross(k, v) * math.sin(a) + k * np.dot(k, v) * (1 - math.cos(a))


def _sign(rng: np.random.Generator) -> float:
    return float(rng.choice([-1.0, 1.0]))


def sample(
    kind: str,
    rng: np.random.Generator,
    severity: int | str,
    scene_obs: np.ndarray | None = None,
    scene: str = "D",
) -> dict[str, Any]:
    """Parameters of one scene perturbation (plain JSON values); ``scene_obs`` places distractors,
    ``scene`` (the env's) is never the one whose desk texture is swapped in."""
    from gevrm_cli.sim import scene as sc

    level = LEVELS[kind][level_of(severity) - 1]
    if kind == "camera":
        orbit, tilt, roll, shift = level
        phi = float(rng.uniform(0, 2 * math.pi))
        return {"orbit_deg": orbit * _sign(rng), "tilt_deg": tilt * _sign(rng), "roll_deg": roll * _sign(rng),
                "target_shift": [shift * math.cos(phi), shift * math.sin(phi), 0.0]}  # fmt: skip
    if kind == "lighting":
        tilt, factor = level
        d = np.array(DEFAULT_LIGHT["lightDirection"])
        d /= np.linalg.norm(d)
        axis = _rotate(np.cross(d, [0.0, 0.0, 1.0]), d, float(rng.uniform(0, 360)))  # random, ⟂ d
        direction = _rotate(d, axis, tilt)
        return {
            "direction": [float(x) for x in direction],
            "tilt_deg": tilt,
            "intensity": factor ** _sign(rng),
        }
    if kind == "desk":
        tint, swap = level
        colour = [float(x) for x in rng.uniform(0, 1, size=3)]
        others = [s for s in sc.SCENES if s != scene]
        texture = str(rng.choice(others)) if swap else None
        return {"tint": tint, "colour": colour, "texture_of_scene": texture}
    if kind == "blocks":
        if level == "swap":
            k = int(rng.integers(1, len(sc.BLOCKS)))  # a cyclic shift: every block gets another's colour
            names = list(sc.BLOCKS)
            return {
                "colours": {b: list(sc.BLOCK_RGBA[names[(i + k) % len(names)]]) for i, b in enumerate(names)}
            }
        out = {}
        for b in sc.BLOCKS:
            r, g, bl, a = sc.BLOCK_RGBA[b]
            h, s, v = colorsys.rgb_to_hsv(r, g, bl)
            turn = level * _sign(rng)
            out[b] = [*colorsys.hsv_to_rgb((h + turn / 360.0) % 1.0, s, v), a]
        return {"hue_deg": level, "colours": out}
    # distractors
    blocks = [] if scene_obs is None else [scene_obs[6 + 6 * i : 8 + 6 * i] for i in range(len(sc.BLOCKS))]
    (x0, y0), (x1, y1) = DESK_BOUNDS
    items = []
    for _ in range(level):
        shape = str(rng.choice(["box", "sphere", "cylinder"]))
        size = float(rng.uniform(0.02, 0.05))
        for _ in range(200):
            xy = rng.uniform((x0, y0), (x1, y1))
            clear = all(np.hypot(*(xy - np.asarray(b))) > 0.07 for b in blocks)
            if clear and all(np.hypot(*(xy - np.asarray(it["xy"]))) > 0.06 for it in items):
                break
        colour = [float(x) for x in rng.uniform(0, 1, size=3)] + [1.0]
        items.append({"shape": shape, "size": size, "xy": [float(xy[0]), float(xy[1])], "colour": colour})
    return {"objects": items}


def _desk_texture(env: Any, scene: str) -> int:
    """Another scene's desk texture, loaded once per env (pybullet cannot unload textures)."""
    import cv2

    from gevrm_cli.sim import scene as sc

    cache = env.__dict__.setdefault("_desk_textures", {})
    if scene not in cache:
        path = Path(env._tmp.name) / f"desk_{scene}.png"
        cv2.imwrite(str(path), cv2.cvtColor(sc.table_texture(sc.get_layout(scene)), cv2.COLOR_RGB2BGR))
        cache[scene] = env.p.loadTexture(str(path))
    return cache[scene]


def apply(env: Any, kind: str, params: dict[str, Any]) -> None:
    """Change the `TabletopEnv` ``env`` as ``params`` say; `restore` undoes it."""
    import pybullet as pb

    from gevrm_cli.sim import env as E
    from gevrm_cli.sim import scene as sc

    p = env.p
    if kind == "camera":
        target = np.array(E.STATIC_TARGET)
        offset, up = np.array(E.STATIC_EYE) - target, np.array(E.STATIC_UP)
        z = np.array([0.0, 0.0, 1.0])
        offset, up = _rotate(offset, z, params["orbit_deg"]), _rotate(up, z, params["orbit_deg"])
        side = np.cross(z, offset)
        offset, up = _rotate(offset, side, params["tilt_deg"]), _rotate(up, side, params["tilt_deg"])
        up = _rotate(up, -offset, params["roll_deg"])
        target = target + np.array(params["target_shift"])
        env._view = p.computeViewMatrix(tuple(target + offset), tuple(target), tuple(up))
    elif kind == "lighting":
        f = params["intensity"]
        env.light = {**DEFAULT_LIGHT, "lightDirection": params["direction"],
                     "lightAmbientCoeff": AMBIENT * f, "lightDiffuseCoeff": DIFFUSE * f}  # fmt: skip
    elif kind == "desk":
        a = params["tint"]
        rgba = [*((1 - a) + a * np.array(params["colour"])), 1.0]
        tex = (
            env.desk_texture
            if params["texture_of_scene"] is None
            else _desk_texture(env, params["texture_of_scene"])
        )
        shape, _ = env.__dict__["_desk_top"]
        p.changeVisualShape(env.table, -1, shapeIndex=shape, textureUniqueId=tex, rgbaColor=rgba)
    elif kind == "blocks":
        for b, rgba in params["colours"].items():
            p.changeVisualShape(env.blocks[b], -1, rgbaColor=rgba)
    elif kind == "distractors":
        uids = env.__dict__.setdefault("_distractors", [])
        for it in params["objects"]:
            s, colour = it["size"], it["colour"]
            if it["shape"] == "box":
                vis = p.createVisualShape(pb.GEOM_BOX, halfExtents=(s / 2, s / 2, s / 2), rgbaColor=colour)
            elif it["shape"] == "sphere":
                vis = p.createVisualShape(pb.GEOM_SPHERE, radius=s / 2, rgbaColor=colour)
            else:
                vis = p.createVisualShape(pb.GEOM_CYLINDER, radius=s / 2, length=s, rgbaColor=colour)
            uids.append(p.createMultiBody(0, -1, vis, (it["xy"][0], it["xy"][1], sc.TABLE_Z + s / 2)))
    else:
        raise ValueError(f"scene perturbation {kind!r}: expected one of {', '.join(SCENE_PERTURBATIONS)}")
    env.__dict__["_scene_perturbed"] = True


def restore(env: Any) -> None:
    """Put the `TabletopEnv` back as built: camera, light, desk, block colours, no distractors."""
    if not env.__dict__.get("_scene_perturbed"):
        return
    from gevrm_cli.sim import env as E
    from gevrm_cli.sim import scene as sc

    p = env.p
    env._view = p.computeViewMatrix(E.STATIC_EYE, E.STATIC_TARGET, E.STATIC_UP)
    env.light = dict(DEFAULT_LIGHT)
    shape, rgba = env.__dict__["_desk_top"]
    p.changeVisualShape(env.table, -1, shapeIndex=shape, textureUniqueId=env.desk_texture, rgbaColor=rgba)
    for b, uid in env.blocks.items():
        p.changeVisualShape(uid, -1, rgbaColor=sc.BLOCK_RGBA[b])
    for uid in env.__dict__.get("_distractors", []):
        p.removeBody(uid)
    env.__dict__["_distractors"] = []
    env.__dict__["_scene_perturbed"] = False


def perturb(
    env: Any, kinds: tuple[str, ...], seeds: dict[str, int], severity: int | str, scene_obs: np.ndarray | None
) -> dict[str, Any]:
    """Restore ``env``, then draw (each kind from its own seed) and apply ``kinds``; return the record."""
    restore(env)
    if "_desk_top" not in env.__dict__:  # the desk top: the base link's widest visual box, as built
        shapes = [d for d in env.p.getVisualShapeData(env.table) if d[1] == -1]
        top = max(range(len(shapes)), key=lambda i: shapes[i][3][0] * shapes[i][3][1])
        env.__dict__["_desk_top"] = (top, shapes[top][7])
    params = {}
    for k in kinds:
        params[k] = sample(k, np.random.default_rng(seeds[k]), severity, scene_obs, env.scene)
        apply(env, k, params[k])
    return {"kinds": list(kinds), "severity": severity, "level": level_of(severity), "params": params}
