"""Evaluation arms: which perturbations, at which severity, composed in which order.

``--perturb`` is ``none``, ``all`` (clean + the paper's five), or a comma list of arms and ``scene``
(one arm per scene perturbation). An arm is one perturbation or several joined by ``+``, applied left
to right (``rotation+noise`` rotates, then adds noise blocks to the rotated image); scene perturbations
change the world before the chain starts. A perturbation is one of the paper's image perturbations
(`gevrm_cli.perturb`), a scene perturbation of the builtin env (`gevrm_cli.sim.scene_perturb`) or a
user function ``module:fn`` called as ``fn(img, rng, severity) -> img`` (uint8 HWC in and out; ``rng`` a
seeded ``numpy.random.Generator`` that restarts from the same state for every frame of a subtask, so
a function that draws its parameters from it keeps them for the subtask; ``severity`` an int 1-5 or
``"paper"``). A user function is recorded by name and the sha256 of its source, and a ``--resume``
with changed source starts its chains over.

``--severity`` is ``paper`` (default), a level 1-5, a comma list (``1,3,5``), a range (``2-4``) or
``all`` (1-5); every arm runs at every listed level. The arm name is the spec with ``@level`` appended
(``rotation@5``, ``rotation+noise@2``); at ``paper`` it is the spec alone, so a default run keeps the arm
names, seeds and results it always had. Any level other than ``paper`` also runs the clean arm (the
severity-0 point of every curve and the control of the paired deltas).

Seeds: every perturbation of an arm draws from ``SeedSequence(seed, spawn_key=(chain, id))`` with an
id fixed per perturbation name, never per level or arm, so ``rotation@1`` ... ``rotation@5`` and
``rotation+noise`` share the rotation's random stream on a chain (common random numbers).

Three axes are not pictures: ``robot-init`` and ``object-swap`` change the state a chain starts from
(`evaluation.start_perturb`; ``object-swap`` has no levels and runs once whatever ``--severity``
lists), ``instruction`` changes what each subtask is told (`evaluation.language`). ``profile`` is every
axis the env supports at levels 1, 3 and 5 (or ``--severity``'s, when it is not ``paper``) next to the
clean arm, in LIBERO-Plus's order of dimensions (`PROFILE_GROUPS`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import inspect
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.language import INSTRUCTION
from gevrm_cli.evaluation.start_perturb import OBJECT_SWAP, ROBOT_INIT
from gevrm_cli.perturb import PAPER, PERTURBATIONS, SEVERITIES, Perturber, check_severity

CAMERAS = {"static": ("rgb_static",), "gripper": ("rgb_gripper",), "both": ("rgb_static", "rgb_gripper")}
USER_RESAMPLE = "subtask"
START_KINDS = (ROBOT_INIT, OBJECT_SWAP)  # edit the state a chain resets to
LANGUAGE_KINDS = (INSTRUCTION,)
UNGRADED = (OBJECT_SWAP,)  # one setting, no severity levels
AXIS_IDS = {ROBOT_INIT: 201, INSTRUCTION: 202, OBJECT_SWAP: 203}
PROFILE = "profile"
PROFILE_LEVELS: list[int | str] = [1, 3, 5]
# LIBERO-Plus's dimensions in its order (objects, camera, robot start, language, light, background,
# noise), each with the axes of gevrm that vary it; scene axes run on the builtin env only
PROFILE_GROUPS = (
    ("objects", (OBJECT_SWAP, "distractors", "blocks")),
    ("camera", ("camera", "shift", "rotation")),
    ("robot", (ROBOT_INIT,)),
    ("language", (INSTRUCTION,)),
    ("light", ("lighting", "color")),
    ("background", ("desk",)),
    ("noise", ("noise", "occlusion")),
)


def scene_kinds() -> tuple[str, ...]:
    """Scene-level perturbations of the builtin env (empty if the sim module is unavailable)."""
    try:
        from gevrm_cli.sim.scene_perturb import SCENE_PERTURBATIONS
    except ImportError:  # pragma: no cover - the sim package ships with gevrm
        return ()
    return SCENE_PERTURBATIONS


@dataclass(frozen=True)
class Arm:
    """One evaluation arm: its name in the results, its perturbations in order, its severity."""

    name: str
    components: tuple[str, ...] = ()
    severity: int | str = PAPER

    @property
    def base(self) -> str:
        """The name without the severity suffix (one robustness curve per base)."""
        return "+".join(self.components) if self.components else "clean"

    @property
    def image(self) -> tuple[str, ...]:
        other = (*scene_kinds(), *START_KINDS, *LANGUAGE_KINDS)
        return tuple(c for c in self.components if c not in other)

    @property
    def scene(self) -> tuple[str, ...]:
        return tuple(c for c in self.components if c in scene_kinds())

    @property
    def start(self) -> tuple[str, ...]:
        return tuple(c for c in self.components if c in START_KINDS)

    @property
    def language(self) -> tuple[str, ...]:
        return tuple(c for c in self.components if c in LANGUAGE_KINDS)


def arm_name(components: tuple[str, ...] | list[str], severity: int | str) -> str:
    base = "+".join(components)
    return base if severity == PAPER else f"{base}@{severity}"


def parse_arm(name: str) -> Arm:
    """The `Arm` an arm name stands for (inverse of `arm_name`)."""
    if name == "clean":
        return Arm("clean")
    base, severity = name, PAPER
    m = re.fullmatch(r"(.+)@([1-5])", name)
    if m:
        base, severity = m.group(1), int(m.group(2))
    return Arm(name, tuple(base.split("+")), severity)


def parse_severities(value: Any) -> list[int | str]:
    """``--severity`` as a list of levels: paper, 1-5, a comma list, a range "2-4" or all."""
    v = str(value).strip().lower()
    if v == "all":
        return list(SEVERITIES)
    levels: list[int | str] = []
    try:
        for tok in (t.strip() for t in v.split(",")):
            m = re.fullmatch(r"(\d+)\s*(?:-|\.\.)\s*(\d+)", tok)
            if m:
                lo, hi = check_severity(m.group(1)), check_severity(m.group(2))
                new = list(range(int(lo), int(hi) + 1))
                if not new:
                    raise ValueError(tok)
            else:
                new = [check_severity(tok)]
            levels += [x for x in new if x not in levels]
    except ValueError:
        raise ConfigError(
            "severity", value, "expected paper, 1-5, a comma list (1,3,5), a range (2-4) or all"
        ) from None
    # paper first, then increasing levels: the order of the report and of the curve's x axis
    return sorted(levels, key=lambda x: -1 if x == PAPER else int(x))


def _component(raw: str, spec: str) -> str:
    c = raw.strip()
    if c.lower() in (*PERTURBATIONS, *scene_kinds(), *START_KINDS, *LANGUAGE_KINDS):
        return c.lower()
    if ":" in c:
        load_user_fn(c)  # fails early with one line when the module or function is missing
        return c
    kinds = ", ".join((*PERTURBATIONS, *scene_kinds(), *START_KINDS, *LANGUAGE_KINDS))
    raise ConfigError(
        "perturb", spec, f"{c!r} is not a perturbation: expected none, all, profile, {kinds}, module:fn, "
        "a comma list or a+b compositions",
    )  # fmt: skip


def profile_axes(env: str = "builtin") -> list[str]:
    """The axes of ``--perturb profile`` on ``env``, in `PROFILE_GROUPS` order."""
    skip = () if env == "builtin" else scene_kinds()  # the scene axes change the builtin env's world
    return [a for _, axes in PROFILE_GROUPS for a in axes if a not in skip]


def arms(perturb: str, severity: Any = PAPER, paired: bool = False, env: str = "builtin") -> list[Arm]:
    """The arms of an evaluation in report order: clean first when it runs, then each arm per level."""
    p = str(perturb).strip()
    levels = parse_severities(severity)
    sweep = levels != [PAPER]
    if p.lower() == "none":
        return [Arm("clean")]
    if p.lower() == PROFILE:
        levels = PROFILE_LEVELS if levels == [PAPER] else levels
        specs, clean = [(k,) for k in profile_axes(env)], True
    elif p.lower() == "all":
        specs, clean = [(k,) for k in PERTURBATIONS], True
    else:
        specs, clean = [], paired or sweep
        for tok in (t for t in p.split(",") if t.strip()):
            if tok.strip().lower() == "scene":  # every scene perturbation, one arm each
                specs += [(k,) for k in scene_kinds() if (k,) not in specs]
                continue
            comps = tuple(_component(c, p) for c in tok.split("+"))
            if len(set(comps)) != len(comps):
                raise ConfigError("perturb", p, f"{tok.strip()!r} names a perturbation twice")
            if comps not in specs:
                specs.append(comps)
        if not specs:
            raise ConfigError("perturb", p, "expected none, all, a perturbation or a comma list")
        # single builtin perturbations in the paper's order (as before), then the rest as given
        singles = [(k,) for k in PERTURBATIONS if (k,) in specs]
        specs = singles + [s for s in specs if s not in singles]
    out = [Arm("clean")] if clean else []
    for s in specs:  # an arm of ungraded axes only (object-swap) runs once, at no level
        out += [Arm(arm_name(s, lv), s, lv) for lv in ([PAPER] if set(s) <= set(UNGRADED) else levels)]
    return out


# ----------------------------------------------------------------------------------------- seeds


def component_id(component: str) -> int:
    """The spawn-key id of a perturbation (1-5 for the paper's five, as `worker.seed_for` uses)."""
    if component in PERTURBATIONS:
        return 1 + PERTURBATIONS.index(component)
    if component in scene_kinds():
        return 101 + scene_kinds().index(component)
    if component in AXIS_IDS:
        return AXIS_IDS[component]
    return 1000 + int(hashlib.sha256(component.encode()).hexdigest()[:8], 16)


def component_seed(seed: int, chain: int, component: str) -> int:
    key = (chain, component_id(component))
    return int(np.random.SeedSequence(entropy=seed, spawn_key=key).generate_state(1)[0])


# ----------------------------------------------------------------------------------------- user functions


@functools.cache
def load_user_fn(name: str) -> tuple[Callable[..., Any], dict[str, Any]]:
    """Import ``module:fn`` and describe it: name, file and sha256 of its source (for the record)."""
    module_name, _, attr = name.partition(":")
    try:
        fn = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, ValueError) as e:
        raise ConfigError("perturb", name, f"cannot load the perturbation function: {e}") from None
    if not callable(fn):
        raise ConfigError("perturb", name, "is not callable; expected fn(img, rng, severity) -> img")
    try:
        source = inspect.getsource(fn)
    except (OSError, TypeError):  # no source (a C function): hash its qualified name instead
        source = f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"
    try:
        file = inspect.getsourcefile(fn)
    except TypeError:
        file = None
    info = {"name": name, "source_sha256": hashlib.sha256(source.encode()).hexdigest(), "file": file}
    return fn, info


class UserPerturber:
    """A ``fn(img, rng, severity) -> img`` with the `Perturber` interface.

    Every frame of a subtask gets a generator restarted from that subtask's seed (drawn from the chain's
    stream), so a function drawing its parameters from ``rng`` keeps them for the subtask; with
    ``resample="step"`` the stream runs on instead, and ``"episode"`` keeps one seed for the chain.
    """

    def __init__(
        self, name: str, seed: int, severity: int | str = PAPER, resample: str | None = None
    ) -> None:
        self.fn, self.info = load_user_fn(name)
        self.name, self.severity, self.resample = name, severity, resample or USER_RESAMPLE
        self.stream = np.random.default_rng(seed)
        self.subtask_seed: int | None = None

    @property
    def params(self) -> dict[str, Any]:
        return {"subtask_seed": self.subtask_seed}

    def reset(self, scope: str = "subtask", seed: int | None = None) -> None:
        if seed is not None:
            self.stream = np.random.default_rng(seed)
        if scope == "episode" or self.resample != "episode" or self.subtask_seed is None:
            self.subtask_seed = int(self.stream.integers(2**63))

    def __call__(self, img: np.ndarray) -> np.ndarray:
        if self.subtask_seed is None:
            self.reset("episode")
        rng = self.stream if self.resample == "step" else np.random.default_rng(self.subtask_seed)
        out = self.fn(np.array(img, copy=True), rng, self.severity)
        out = np.asarray(out)
        if out.shape != np.shape(img) or out.dtype != np.uint8:
            raise ConfigError(
                "perturb", self.name, f"returned {out.dtype} {out.shape}; expected uint8 {np.shape(img)}"
            )
        return out


class ComposedPerturber:
    """Several perturbers applied left to right; reset and params pass through to each."""

    def __init__(self, names: list[str], perturbers: list[Any]) -> None:
        self.names, self.perturbers = names, perturbers
        self.resample = "+".join(p.resample for p in perturbers)

    @property
    def params(self) -> dict[str, Any]:
        return {n: p.params for n, p in zip(self.names, self.perturbers)}

    def reset(self, scope: str = "subtask", seed: int | None = None) -> None:
        for p in self.perturbers:
            p.reset(scope)

    def __call__(self, img: Any) -> Any:
        for p in self.perturbers:
            img = p(img)
        return img


def make_perturber(cfg: Any, name: str, chain: int) -> tuple[Any, int | None, dict[str, Any] | None]:
    """(perturber of an arm's image perturbations or None, its seed, what to record beyond the defaults).

    The record is None for one of the paper's perturbations at ``paper`` severity (records as before).
    """
    arm = parse_arm(name)
    resample = None if cfg.resample == "auto" else cfg.resample
    names, perturbers, seeds = [], [], {}
    for c in arm.image:
        seeds[c] = component_seed(cfg.seed, chain, c)
        if c in PERTURBATIONS:
            perturbers.append(Perturber(c, seed=seeds[c], resample=resample, severity=arm.severity))
        else:
            perturbers.append(UserPerturber(c, seeds[c], arm.severity, resample))
        names.append(c)
    for c in (*arm.scene, *arm.start, *arm.language):
        seeds[c] = component_seed(cfg.seed, chain, c)
    first = seeds[arm.components[0]] if arm.components else None
    perturber = None
    if len(perturbers) == 1:
        perturber = perturbers[0]
    elif perturbers:
        perturber = ComposedPerturber(names, perturbers)
    plain = len(arm.components) == 1 and arm.components[0] in PERTURBATIONS and arm.severity == PAPER
    if plain:
        return perturber, first, None
    record: dict[str, Any] = {"components": list(arm.components), "severity": arm.severity, "seeds": seeds}
    users = [load_user_fn(c)[1] for c in arm.image if c not in PERTURBATIONS]
    if users:
        record["user"] = users
    return perturber, first, record


def describe(arm_names: list[str]) -> dict[str, Any]:
    """For results.json meta: each arm's perturbations (in order) and severity, user functions' hashes."""
    out: dict[str, Any] = {}
    for n in arm_names:
        a = parse_arm(n)
        entry: dict[str, Any] = {"components": list(a.components), "severity": a.severity}
        users = [load_user_fn(c)[1] for c in a.image if c not in PERTURBATIONS]
        if users:
            entry["user"] = users
        out[n] = entry
    return out


def key_extras(arm_names: list[str]) -> dict[str, Any]:
    """What a resume must also match beyond the config fields: the source of user functions."""
    users = sorted({c for n in arm_names for c in parse_arm(n).image if c not in PERTURBATIONS})
    if not users:
        return {}
    return {"user_perturbations": {u: load_user_fn(u)[1]["source_sha256"] for u in users}}


# ----------------------------------------------------------------------------------------- scene perturbations


def check_env(env: str, arm_names: list[str]) -> None:
    """Refuse scene perturbations outside the builtin env (they change its pybullet world)."""
    scene = sorted({c for n in arm_names for c in parse_arm(n).scene})
    if scene and env != "builtin":
        raise ConfigError(
            "perturb", "+".join(scene), f"scene perturbations need --env builtin (not {env}); "
            "--env calvin supports the image perturbations only",
        )  # fmt: skip


def prepare_scene(
    env: Any, cfg: Any, name: str, chain: int, condition: dict[str, Any]
) -> dict[str, Any] | None:
    """Set the builtin env's scene for (arm, chain) before its reset; the record of what was drawn.

    Every arm restores the scene first (the env is reused across units), so a clean or image arm
    after a scene arm sees the env as built. Each scene perturbation draws from its own seed of the
    chain (`component_seed`), so the same seed and chain always give the same scene.
    """
    raw = getattr(env, "raw", None)
    arm = parse_arm(name)
    if cfg.env != "builtin" or raw is None or not hasattr(raw, "blocks"):
        return None
    from gevrm_cli.sim import scene_perturb

    if not arm.scene:
        scene_perturb.restore(raw)
        return None
    from gevrm_cli.sim.scene import state_for_initial_condition

    _, scene_obs = state_for_initial_condition(env.scene, condition, None)  # where reset_to puts the blocks
    seeds = {c: component_seed(cfg.seed, chain, c) for c in arm.scene}
    info = scene_perturb.perturb(raw, arm.scene, seeds, arm.severity, scene_obs)
    info["seeds"] = seeds
    return info
