"""Start-state perturbations: the arm's initial configuration (``robot-init``) and the blocks' places
(``object-swap``, a memorisation probe). Both edit the ``(robot_obs, scene_obs)`` a chain resets to, so
they apply to any env whose ``reset_to(condition, edit=fn)`` honours ``fn`` (the builtin env and
calvin_env, in or out of process), whatever the policy (ws://, module:Class, builtin).

robot-init: the TCP moves by a fixed distance in a random direction (azimuth uniform, elevation
uniform in [-30°, 60°], so the gripper stays clear of the desk), solved for the 7 arm joints with a
damped least-squares IK that keeps the TCP orientation, then every joint gets a fixed-size offset of
random sign (clipped to the Panda's limits). Direction and signs are drawn once per chain from the
chain's seed, the level only scales them, so ``robot-init@1`` ... ``@5`` share one random stream.

| level | TCP offset | joint noise (each joint, ±) |
|---|---|---|
| 1 | 1 cm | 0.005 rad |
| 2 | 2 cm | 0.01 rad |
| 3 | 4 cm | 0.02 rad |
| 4 | 6 cm | 0.035 rad |
| 5 | 8 cm | 0.05 rad |

The joint noise moves the TCP a little further (by about a quarter); each record keeps the TCP
displacement that resulted (``tcp_moved_m``) next to the joints.

``paper`` means level 3 (the paper has no such perturbation). The forward kinematics is the Panda's
(Franka's DH table, flange 0.107 m, hand turned -45°, TCP 0.14 m along the hand: CALVIN's
``panda_longer_finger``), the same arm in the builtin env and in calvin_env.

object-swap: at chain start the three blocks exchange places by a permutation σ (block b is put
where block σ(b) was, with its pose) chosen, seeded per chain, among those that keep the chain's
five tasks symbolically feasible (CALVIN's task model, `sequences.check_sequence`) and that move
every block the chain names (else at least one). The instruction still names the block by its own
colour: "solved the instructed task" is the task's oracle; "did the memorised motion" is the oracle
of the task the unswapped scene would have asked for, i.e. the same task on the block that now lies
where the instructed block used to. It has no severity levels (one permutation per chain).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from gevrm_cli.evaluation.sequences import check_sequence

ROBOT_INIT = "robot-init"
OBJECT_SWAP = "object-swap"
PAPER_EQUIVALENT = 3
ROBOT_INIT_LEVELS = ((0.01, 0.005), (0.02, 0.01), (0.04, 0.02), (0.06, 0.035), (0.08, 0.05))  # (m, rad)
ELEVATION_DEG = (-30.0, 60.0)
COLOURS = ("red", "blue", "pink")  # the order of the blocks in scene_obs (6 values each from index 6)

# Franka Panda, Craig's DH convention: (a, d, alpha) per joint (Franka's published table).
_DH = ((0.0, 0.333, 0.0), (0.0, 0.0, -math.pi / 2), (0.0, 0.316, math.pi / 2), (0.0825, 0.0, math.pi / 2),
       (-0.0825, 0.384, -math.pi / 2), (0.0, 0.0, math.pi / 2), (0.088, 0.0, math.pi / 2))  # fmt: skip
_FLANGE, _HAND_YAW, _TCP = 0.107, -math.pi / 4, 0.14
ROBOT_BASE = (-0.34, -0.46, 0.24)  # CALVIN's (and the builtin env's) robot base; the arm is not rotated
PANDA_LL = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_UL = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def level_of(severity: int | str) -> int:
    return PAPER_EQUIVALENT if severity == "paper" else int(severity)


# ----------------------------------------------------------------------------------------- robot-init


def _link(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array(
        [[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]]
    )


def panda_tcp(q: np.ndarray) -> np.ndarray:
    """The TCP's 4x4 world pose for the 7 arm joints ``q`` (matches ``TabletopEnv`` to ~1e-8 m)."""
    m = np.eye(4)
    m[:3, 3] = ROBOT_BASE
    for (a, d, alpha), theta in zip(_DH, q):
        m = m @ _link(a, d, alpha, float(theta))
    return m @ _link(0, _FLANGE, 0, 0) @ _link(0, 0, 0, _HAND_YAW) @ _link(0, _TCP, 0, 0)


def _pose_error(m: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    r = rot @ m[:3, :3].T  # remaining rotation, as an axis-angle vector (small)
    w = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return np.concatenate([pos - m[:3, 3], w])


def ik_offset(q0: np.ndarray, offset: np.ndarray, iters: int = 100) -> np.ndarray:
    """Joints that move the TCP of ``q0`` by ``offset`` (m, world frame) at the same orientation."""
    start = panda_tcp(q0)
    pos, rot = start[:3, 3] + offset, start[:3, :3]
    q = np.array(q0, dtype=np.float64)
    for _ in range(iters):
        err = _pose_error(panda_tcp(q), pos, rot)
        if np.linalg.norm(err) < 1e-7:
            break
        jac = np.empty((6, 7))
        for j in range(7):  # numerical Jacobian: 7 FK calls, cheap next to a chain
            dq = q.copy()
            dq[j] += 1e-6
            jac[:, j] = -(_pose_error(panda_tcp(dq), pos, rot) - err) / 1e-6
        q = np.clip(q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err), PANDA_LL, PANDA_UL)
    return q


def sample_robot_init(rng: np.random.Generator) -> dict[str, Any]:
    """The chain's random part (the same at every level): a unit direction and 7 joint-noise signs."""
    az = float(rng.uniform(0, 2 * math.pi))
    el = math.radians(float(rng.uniform(*ELEVATION_DEG)))
    direction = [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    signs = [float(s) for s in rng.choice([-1.0, 1.0], size=7)]
    return {"direction": direction, "signs": signs}


def _euler_xyz(r: np.ndarray) -> np.ndarray:
    from gevrm_cli.sim.tasks import matrix_to_euler_xyz

    return np.radians(matrix_to_euler_xyz(r))


def perturb_robot_obs(
    robot_obs: np.ndarray, draw: dict[str, Any], severity: int | str
) -> tuple[np.ndarray, dict[str, Any]]:
    """``robot_obs`` with perturbed joints (and the TCP pose they give) and the record of what changed."""
    level = level_of(severity)
    dist, noise = ROBOT_INIT_LEVELS[level - 1]
    q0 = np.asarray(robot_obs[7:14], dtype=np.float64)
    offset = dist * np.asarray(draw["direction"])
    q = np.clip(ik_offset(q0, offset) + noise * np.asarray(draw["signs"]), PANDA_LL, PANDA_UL)
    out = np.array(robot_obs, dtype=np.float64, copy=True)
    m = panda_tcp(q)
    out[0:3], out[3:6], out[7:14] = m[:3, 3], _euler_xyz(m[:3, :3]), q
    moved = m[:3, 3] - panda_tcp(q0)[:3, 3]
    return out, {
        "level": level,
        "tcp_offset_m": dist,
        "joint_noise_rad": noise,
        **draw,
        "joints": [float(x) for x in q],
        "tcp_moved_m": [float(x) for x in moved],  # offset + the joint noise's share
    }


# ----------------------------------------------------------------------------------------- object-swap


def swapped_condition(condition: dict[str, Any], sigma: dict[str, str]) -> dict[str, Any]:
    """The symbolic state after block ``c`` moves to where block ``sigma[c]`` was."""
    out = dict(condition)
    for c, src in sigma.items():
        out[f"{c}_block"] = condition[f"{src}_block"]
    return out


def named_colours(tasks: list[str] | tuple[str, ...]) -> list[str]:
    """The block colours the chain's tasks name, in order of first mention."""
    out: list[str] = []
    for t in tasks:
        for c in COLOURS:
            if f"_{c}_" in f"_{t}_" and c not in out:
                out.append(c)
    return out


def plan_swap(
    condition: dict[str, Any], tasks: list[str] | tuple[str, ...], rng: np.random.Generator
) -> dict[str, Any]:
    """The permutation of one chain (see the module docstring), or ``{"sigma": None, "reason": ...}``."""
    named = named_colours(tasks)
    feasible, moves_named, moves_all = [], [], []
    for perm in itertools.permutations(COLOURS):
        sigma = dict(zip(COLOURS, perm))
        if all(c == s for c, s in sigma.items()):
            continue
        new = swapped_condition(condition, sigma)
        if not check_sequence(new, list(tasks)):
            continue  # the chain would ask for something impossible
        feasible.append(sigma)
        # the three blocks always lie in three different places, so sigma[c] != c moves block c
        moved = [c for c in named if sigma[c] != c]
        if moved:
            moves_named.append(sigma)
        if named and len(moved) == len(named):
            moves_all.append(sigma)
    pool = moves_all or moves_named or feasible
    u = float(rng.random())  # always one draw, so the stream does not depend on the pool
    if not pool:
        return {"sigma": None, "reason": "no permutation of the blocks keeps this chain feasible"}
    sigma = pool[min(int(u * len(pool)), len(pool) - 1)]
    return {
        "sigma": sigma,
        "condition": swapped_condition(condition, sigma),
        "named": named,
        "moves_every_named_block": pool is moves_all,
    }


def swap_scene_obs(scene_obs: np.ndarray, sigma: dict[str, str]) -> np.ndarray:
    """``scene_obs`` with block ``c``'s pose (position and orientation) taken from block ``sigma[c]``."""
    out = np.array(scene_obs, dtype=np.float64, copy=True)
    for i, c in enumerate(COLOURS):
        j = COLOURS.index(sigma[c])
        out[6 + 6 * i : 12 + 6 * i] = scene_obs[6 + 6 * j : 12 + 6 * j]
    return out


def memorised_task(task: str, sigma: dict[str, str] | None) -> str | None:
    """The task the unswapped scene would have asked for: ``task`` on the block now lying where the
    instructed block was; None when ``task`` names no block or that block did not move."""
    if sigma is None:
        return None
    for c in COLOURS:
        if f"_{c}_" in f"_{task}_":
            there = next(d for d, s in sigma.items() if s == c)  # the block that took c's place
            return None if there == c else task.replace(f"_{c}_", f"_{there}_")
    return None


# ----------------------------------------------------------------------------------------- one chain


def start_edit(
    components: tuple[str, ...],
    severity: int | str,
    seeds: dict[str, int],
    condition: dict[str, Any],
    tasks: list[str] | tuple[str, ...],
) -> tuple[Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None, dict[str, Any]]:
    """(the ``edit(robot_obs, scene_obs)`` an env's reset applies, the record filled in as it runs)."""
    record: dict[str, Any] = {}
    draw = sample_robot_init(np.random.default_rng(seeds[ROBOT_INIT])) if ROBOT_INIT in components else None
    swap = (
        plan_swap(condition, tasks, np.random.default_rng(seeds[OBJECT_SWAP]))
        if OBJECT_SWAP in components
        else None
    )
    if swap is not None:
        record[OBJECT_SWAP] = swap
    if draw is None and (swap is None or swap["sigma"] is None):
        return None, record

    def edit(robot_obs: np.ndarray, scene_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if draw is not None:
            robot_obs, record[ROBOT_INIT] = perturb_robot_obs(robot_obs, draw, severity)
        if swap is not None and swap["sigma"] is not None:
            scene_obs = swap_scene_obs(scene_obs, swap["sigma"])
        return robot_obs, scene_obs

    return edit, record
