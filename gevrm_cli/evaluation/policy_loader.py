"""Policies the evaluator can run, by name (``expert``, ``random``, ``gevrm``) or as ``module:Class``.

The interface is CALVIN's ``CalvinBaseModel`` (docs/calvin.md §2.1): ``reset()`` before every subtask and
``step(obs, instruction) -> (7,)`` relative action, where ``obs`` is the env's observation dict and
``instruction`` the raw string. Optional hooks the rollout calls when present:

* ``bind(env, task)`` before each subtask, for privileged policies (the scripted expert) that read the
  simulator instead of pixels;
* ``seed(seed)`` at the start of each chain, so a stochastic policy is a pure function of (seed, chain)
  and results do not depend on how chains are spread over workers;
* ``describe() -> dict`` for the policy identity written into every result file;
* ``fork()`` and a classmethod ``step_batch(members, obs_list, instructions) -> (B, 7)``, for
  ``--envs-per-worker K`` (`evaluation.lockstep`): a fork has its own episode state and shares the
  weights, and ``step_batch`` steps B forks at once (one batched forward); without them each slot
  loads its own policy and is stepped alone.

A trained policy plugs in with one line in ``POLICY_FACTORIES`` (a lazy import inside the factory), or
without touching gevrm as ``--policy mypkg.mymod:MyPolicy`` (constructed with ``checkpoint=``/``device=``
when its ``__init__`` accepts them), or out of process as ``--policy ws://HOST:PORT``: a server speaking
openpi's websocket protocol (`evaluation.remote`; ``gevrm serve`` is one).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from gevrm_cli.errors import ConfigError


@runtime_checkable
class Policy(Protocol):
    """What every evaluated policy implements (CALVIN's ``CalvinBaseModel``); the hooks above are optional."""

    def reset(self) -> None: ...

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray: ...


class ExpertPolicy:
    """The privileged scripted expert (`sim.expert.ScriptedExpert`); needs the builtin env."""

    def __init__(self) -> None:
        self._expert: Any = None
        self._env: Any = None

    def bind(self, env: Any, task: str) -> None:
        from gevrm_cli.sim.env import TabletopEnv
        from gevrm_cli.sim.expert import ScriptedExpert

        if not isinstance(env, TabletopEnv):
            raise ConfigError(
                "policy", "expert", "the scripted expert reads the simulator; use --env builtin"
            )
        if self._expert is None or env is not self._env:
            self._expert, self._env = ScriptedExpert(env), env
        self._expert.reset(task)

    def reset(self) -> None:
        pass

    def fork(self) -> ExpertPolicy:
        return ExpertPolicy()

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        if self._expert is None:
            raise RuntimeError("ExpertPolicy.step called before bind(env, task)")
        return np.asarray(self._expert.act(obs), dtype=np.float64)

    def describe(self) -> dict[str, Any]:
        return {"name": "expert", "class": "gevrm_cli.sim.expert.ScriptedExpert", "privileged": True}


class RandomPolicy:
    """Uniform random relative actions in [-1, 1]^6 and a random ±1 gripper: the floor of the table."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def fork(self) -> RandomPolicy:
        return RandomPolicy()

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        a = self._rng.uniform(-1.0, 1.0, size=7)
        a[6] = 1.0 if a[6] > 0 else -1.0
        return a

    def describe(self) -> dict[str, Any]:
        return {"name": "random", "class": f"{__name__}.RandomPolicy", "privileged": False}


PolicyFactory = Callable[..., Any]


def _gevrm_policy(
    checkpoint: str | None = None, device: str = "cpu", options: dict[str, Any] | None = None
) -> Any:
    """GEVRM's closed loop (Algorithm 1); ``checkpoint`` is a policy checkpoint or a gevrm YAML, and
    ``options`` (``GevrmPolicyConfig`` fields) override its settings. Evaluation supplies what needs
    the simulator: oracle goals and the privileged task input."""
    from gevrm_cli.evaluation.oracle_goals import OracleGoals
    from gevrm_cli.instructions import instruction_one_hot
    from gevrm_cli.policies.gevrm.factory import load_agent

    return load_agent(
        checkpoint, device, oracle=OracleGoals, task_vector=instruction_one_hot, overrides=options
    )


# name -> factory(checkpoint=None | str, device="cpu"). Factories import their heavy modules lazily.
POLICY_FACTORIES: dict[str, PolicyFactory] = {
    "expert": lambda checkpoint=None, device="cpu": ExpertPolicy(),
    "random": lambda checkpoint=None, device="cpu": RandomPolicy(),
    "gevrm": _gevrm_policy,
}


def _check_policy(obj: Any, name: str) -> Policy:
    missing = [m for m in ("reset", "step") if not callable(getattr(obj, m, None))]
    if missing or not isinstance(obj, Policy):
        raise ConfigError("policy", name, f"{type(obj).__name__} has no {' or '.join(missing)}() method")
    return obj


def load_policy(
    name: str,
    checkpoint: str | None = None,
    device: str = "cpu",
    action_chunk: int = 1,
    options: dict[str, Any] | None = None,
) -> Policy:
    """Build a policy from a registered name, ``module:Class`` (one importlib call, clear errors) or a
    ``ws://`` URL (``action_chunk``: actions of each answer executed open loop). ``options`` are gevrm's
    closed-loop settings (``EvalConfig.policy_options``); other policies take none."""
    if options and name != "gevrm":
        key = next(iter(options))
        raise ConfigError(f"policy.{key}", options[key], f"policy {name!r} takes no settings")
    from gevrm_cli.evaluation.remote import RemotePolicy, is_remote

    if is_remote(name):
        if checkpoint is not None:
            raise ConfigError("checkpoint", checkpoint, "a ws:// policy is loaded by its server, not here")
        return RemotePolicy(name, action_chunk=action_chunk)
    if action_chunk != 1:
        raise ConfigError(
            "action_chunk",
            action_chunk,
            "applies to ws:// policies (gevrm's: policy.action_chunk)",
        )
    if name == "gevrm":
        return _check_policy(_gevrm_policy(checkpoint, device, options), name)
    if name in POLICY_FACTORIES:
        return _check_policy(POLICY_FACTORIES[name](checkpoint=checkpoint, device=device), name)
    if ":" not in name:
        known = ", ".join(sorted(POLICY_FACTORIES))
        raise ConfigError("policy", name, f"unknown policy (known: {known}, or module:Class)")
    module_name, _, attr = name.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ConfigError("policy", name, f"cannot import module {module_name!r}: {e}") from None
    cls = getattr(module, attr, None)
    if cls is None or not callable(cls):
        raise ConfigError("policy", name, f"module {module_name!r} has no class {attr!r}")
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        params = {}
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    kwargs = {
        k: v
        for k, v in (("checkpoint", checkpoint), ("device", device))
        if (k in params or accepts_any) and (v is not None or k == "device")
    }
    if checkpoint is not None and "checkpoint" not in kwargs:
        raise ConfigError(
            "policy", name, f"{attr}.__init__ takes no checkpoint= argument but --checkpoint was given"
        )
    return _check_policy(cls(**kwargs), name)


def agent_yaml_notice(checkpoint: str | None) -> str | None:
    """The one-line deprecation notice for a gevrm agent YAML given as ``--checkpoint`` (None otherwise):
    its fields belong in an eval recipe's ``policy:`` block or in ``--set policy.<field>=...``."""
    if not checkpoint or Path(checkpoint).suffix not in (".yaml", ".yml"):
        return None
    return (
        f"--checkpoint {checkpoint}: an agent YAML as --checkpoint is deprecated; move its fields under an "
        "eval recipe's policy: block (name: gevrm, checkpoint: the policy folder, goals, planner, ...) and "
        "run gevrm eval --recipe eval.yaml, or pass them as --set policy.<field>=..."
    )


def checkpoint_sha256(checkpoint: str | None) -> str | None:
    """SHA-256 of a checkpoint file, or of ``model.safetensors`` (else all files) in a checkpoint folder."""
    from gevrm_cli.utils import sha256_file

    if not checkpoint:
        return None
    path = Path(checkpoint)
    if path.is_file():
        return sha256_file(path)
    if path.is_dir():
        model = path / "model.safetensors"
        if model.is_file():
            return sha256_file(model)
        import hashlib

        h = hashlib.sha256()
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f.relative_to(path).as_posix().encode())
            h.update(sha256_file(f).encode())
        return h.hexdigest()
    return None


def _weights_file(path: Path) -> Path | None:
    from gevrm_cli.checkpoint import MODEL_FILE, resolve_checkpoint
    from gevrm_cli.errors import GevrmError

    if path.is_file() and path.suffix == ".safetensors":
        return path
    try:
        return resolve_checkpoint(path) / MODEL_FILE
    except GevrmError:
        return None


_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def _sha256_cached(file: Path) -> str:
    """sha256 of a file, computed once per (path, size, mtime) in this process (config_key runs per chain)."""
    from gevrm_cli.utils import sha256_file

    st = file.stat()
    key = (str(file.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        _SHA_CACHE[key] = sha256_file(file)
    return _SHA_CACHE[key]


def checkpoint_weights(
    checkpoint: str | None, options: dict[str, Any] | None = None
) -> dict[str, dict[str, str]] | None:
    """The ``model.safetensors`` a checkpoint runs, each with its sha256: the policy (a checkpoint
    folder, or a gevrm YAML's ``checkpoint:``) and, with goals=planner, the planner (with goals=oracle,
    the ``oracle_vae``) named by the YAML or by ``options`` (gevrm's ``policy:`` settings, over the YAML's; paths relative to the YAML as
    policies.gevrm.factory.load_agent_config reads them). None when there are none."""
    if not checkpoint:
        return None
    path = Path(checkpoint)
    is_yaml = path.suffix in (".yaml", ".yml") and path.is_file()
    if is_yaml:
        import yaml

        body = yaml.safe_load(path.read_text()) or {}
        if not isinstance(body, dict):
            return None
    elif path.exists():
        body = {"checkpoint": checkpoint, "goals": "oracle"}  # a folder runs oracle goals unless options say
    else:
        return None
    body = {**body, **(options or {})}

    def near(p: str) -> Path:
        q = Path(p)
        return path.parent / q if is_yaml and not q.is_absolute() and not q.exists() else q

    roles: dict[str, Path] = {}
    if body.get("checkpoint"):
        roles["policy"] = near(str(body["checkpoint"]))
    if body.get("planner") and body.get("goals", "planner") == "planner":
        roles["planner"] = near(str(body["planner"]))
    if body.get("oracle_vae") and body.get("goals") == "oracle":  # its decoding is what the policy sees
        roles["oracle_vae"] = near(str(body["oracle_vae"]))
    out = {}
    for role, p in roles.items():
        file = _weights_file(p)
        if file is not None and file.is_file():
            out[role] = {"path": str(file.resolve()), "sha256": _sha256_cached(file)}
    return out or None


def policy_identity(
    policy: Any, name: str, checkpoint: str | None, options: dict[str, Any] | None = None
) -> dict[str, Any]:
    """What ran: the name, the class, the checkpoint path and its hash, plus the policy's own describe()
    (``options``: gevrm's ``policy:`` settings, which may name the planner)."""
    ident: dict[str, Any] = {"name": name, "class": f"{type(policy).__module__}.{type(policy).__qualname__}"}
    describe = getattr(policy, "describe", None)
    if callable(describe):
        ident.update(describe())
        ident["name"] = name
    ident["checkpoint"] = checkpoint
    ident["checkpoint_sha256"] = checkpoint_sha256(checkpoint)
    ident["weights"] = checkpoint_weights(checkpoint, options)  # a YAML's hash alone misses retrained weights
    plan = algorithm1_record(policy)
    if plan is not None:
        ident["algorithm1"] = plan
    return ident


def algorithm1_record(policy: Any) -> dict[str, Any] | None:
    """GEVRM's plan geometry with units (pixel frames, latent frames, control steps) for results.json,
    and how often the planner's training masks gave its conditioning; None for other policies."""
    from gevrm_cli.errors import GevrmError
    from gevrm_cli.policies.gevrm.algorithm1 import FRAME_UNIT, check_planner_condition

    c = getattr(policy, "config", None)
    if c is None or not all(hasattr(c, k) for k in ("goal_frames", "condition_frames", "replan_every")):
        return None
    rec: dict[str, Any] = {
        "goal_frames": int(c.goal_frames),
        "condition_frames": int(c.condition_frames),
        "frames_unit": FRAME_UNIT,
        "replan_every": int(c.replan_every),
        "replan_unit": "control steps",
        "goal_offset": int(getattr(c, "goal_offset", 0)),
    }
    pcfg = getattr(getattr(policy, "planner", None), "cfg", None)
    if pcfg is not None and getattr(c, "goals", "planner") == "planner":
        try:
            rec |= check_planner_condition(pcfg, int(c.condition_frames), int(c.goal_frames))
        except GevrmError as e:  # recorded; refusing is the job of the config-time check
            rec["planner_condition_error"] = str(e)
    return rec
