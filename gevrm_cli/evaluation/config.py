"""`EvalConfig`: what `gevrm eval` runs (policy, chains, arms, env, workers, output), validated at construction.

Its own module so the runner, the record store, the workers and the lockstep slots all name it without
importing one another.

    cfg = EvalConfig(policy="expert", chains=10, perturb="rotation", paired=True, out=Path("runs/eval"))
    cfg.arms()          # ["clean", "rotation"]
    cfg.chain_list()    # [0, 1, ..., 9]
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation.sequences import EP_LEN, NUM_SEQUENCES


@dataclass
class EvalConfig:
    """Closed-loop evaluation on the CALVIN protocol (docs/calvin.md §2)."""

    policy: str = "expert"
    """Policy name (expert, random, gevrm), module:Class, or ws://HOST:PORT (an openpi-protocol server)."""
    checkpoint: str | None = None
    """Checkpoint file/folder handed to the policy factory."""
    policy_options: dict[str, Any] = field(default_factory=dict)
    """gevrm's closed-loop settings (``GevrmPolicyConfig`` fields: goals, planner, replan_every, temperature, …)
    over those of ``checkpoint``; a recipe's ``policy:`` block or ``--set policy.replan_every=10`` fills it."""
    chains: int = NUM_SEQUENCES
    """Chains of 5 instructions: the first N of CALVIN's 1000 (the protocol uses 1000)."""
    chain_ids: str | None = None
    """Evaluate these chains of CALVIN's 1000 instead of the first N, e.g. "13,40-59" (rerun failures)."""
    seed: int = 0
    """Seeds the policy and the perturbations per chain (initial states are CALVIN's own)."""
    workers: int = 0
    """Worker processes (0 = run in this process). Results do not depend on it."""
    perturb: str = "none"
    """none, shift, rotation, color, occlusion, noise, a+b (composed, in order), module:fn (fn(img, rng, severity)
    -> img), camera, lighting, desk, blocks, distractors or scene (builtin env), robot-init (the arm starts elsewhere:
    severity 1-5 = TCP moved 1/2/4/6/8 cm plus joint noise ±0.005/0.01/0.02/0.035/0.05 rad), instruction (1 CALVIN's
    phrasing, 2 synonyms, 3 rephrased, 4 + an irrelevant clause, 5 another feasible task's), object-swap (blocks
    change places; no levels), a comma list, all (= clean + the five image ones), or profile (every axis at 1, 3, 5
    beside clean)."""
    severity: str = "paper"
    """paper (the paper's setting), a level 1-5, a comma list, a range 2-4, or all (see gevrm_cli.perturb)."""
    relative_to: Path | None = None
    """A reference run's results.json: corruption errors relative to it (ImageNet-C's CE)."""
    paired: bool = False
    """Also run the clean arm on the same chains and seeds as every perturbed arm."""
    resample: str = "auto"
    """When perturbation parameters are redrawn: auto (noise per step, the rest per subtask), subtask, episode, step."""
    cameras: tuple[str, ...] = ("rgb_static",)
    """Observation images the perturbation applies to."""
    env: str = "builtin"
    """builtin (gevrm's pybullet mimic), calvin (the real calvin_env), or module:factory (factory(cfg) -> EvalEnv,
    see evaluation.envs.EvalEnv)."""
    scene: str = "D"
    """Evaluation scene (CALVIN evaluates on D)."""
    renderer: str = "tiny"
    """tiny (CPU TinyRenderer) or egl."""
    static_size: int = 200
    """Static camera image side (CALVIN: 200)."""
    gripper_size: int = 84
    """Gripper camera image side (CALVIN: 84); 0 renders none."""
    button_bug: bool | None = None
    """Builtin env (None: false): true resets the button's logical state to OFF whatever the LED shows, as the pinned
    calvin_env does, so turn_off_led from a lit LED takes two presses (docs/calvin.md §3.9). Default false
    (HEAD's fixed logic, which the recorded figures used: README, "Evaluating on the CALVIN protocol"); set
    true for parity with calvin_env."""
    ep_len: int = EP_LEN
    """Step budget per subtask (CALVIN: 360)."""
    out: Path = Path("runs/eval")
    """Output folder: chains.jsonl, results.json, results.md, eval_config.json."""
    resume: bool = False
    """Continue the evaluation recorded in out."""
    overwrite: bool = False
    """Discard what out holds and start over."""
    video_dir: Path | None = None
    """Write perturbed|clean mp4s of the first video_count chains of each arm here."""
    video_count: int = 3
    """How many chains per arm get a video when video_dir is set."""
    calvin_root: Path | None = None
    """--env calvin: a CALVIN split (validation/) or dataset folder (task_D_D), or the calvin_env repo."""
    calvin_env_repo: Path | None = None
    """--env calvin: calvin_env checkout whose conf/ builds the env for a split without .hydra (default:
    the one calvin_env is imported from)."""
    calvin_python: Path | None = None
    """--env calvin: a Python that can import calvin_env, to run it out of process."""
    device: str = "auto"
    """torch device for learned policies: auto (cuda when CUDA is available, else cpu), cpu, cuda, cuda:N.
    Under torchrun, cuda is each rank's cuda:LOCAL_RANK (``utils.resolve_device``)."""
    action_chunk: int = 1
    """Actions of each answered chunk executed open loop before the next query: ws:// policies, and gevrm's
    closed loop (moved into ``policy_options`` as its ``action_chunk``)."""
    envs_per_worker: int = 1
    """Environments stepped in lockstep per process, one batched policy forward per step. Results do not depend on it."""
    shard_wait_s: float = 86400.0
    """Under torchrun, how long rank 0 waits for the other ranks' chains before giving up."""

    def __post_init__(self) -> None:
        if self.chains < 1:
            raise ConfigError("chains", self.chains, "must be >= 1")
        if self.workers < 0:
            raise ConfigError("workers", self.workers, "must be >= 0")
        if self.ep_len < 1:
            raise ConfigError("ep_len", self.ep_len, "must be >= 1")
        if self.envs_per_worker < 1:
            raise ConfigError("envs_per_worker", self.envs_per_worker, "must be >= 1")
        if self.action_chunk < 1:
            raise ConfigError("action_chunk", self.action_chunk, "must be >= 1")
        self._check_policy_options()
        if self.device == "auto":  # resolved here, unindexed, so every rank and worker has one config key
            self.device = _auto_device(self.policy)
        if self.action_chunk != 1 and not self.policy.startswith(("ws://", "wss://")):
            raise ConfigError("action_chunk", self.action_chunk, "applies to ws:// and gevrm policies only")
        if self.env not in ("builtin", "calvin") and ":" not in self.env:
            raise ConfigError("env", self.env, "must be builtin, calvin or module:factory")
        if self.renderer not in ("tiny", "egl"):
            raise ConfigError("renderer", self.renderer, "must be tiny or egl")
        if self.resample not in ("auto", "subtask", "episode", "step"):
            raise ConfigError("resample", self.resample, "must be auto, subtask, episode or step")
        if self.resume and self.overwrite:
            raise ConfigError("resume", self.resume, "--resume and --overwrite exclude each other")
        if self.env == "calvin" and self.calvin_root is None:
            raise ConfigError("calvin_root", None, "--env calvin needs --calvin-root PATH")
        if self.static_size < 0 or self.gripper_size < 0:
            raise ConfigError("static_size", self.static_size, "image sizes must be >= 0")
        self.cameras = tuple(self.cameras)
        self.severity = str(self.severity)
        if self.gripper_size == 0 and "rgb_gripper" in self.cameras and self.env == "builtin":
            raise ConfigError("cameras", self.cameras, "the gripper camera is off (--gripper-size 0)")
        arms_mod.check_env(self.env, self.arms())  # validates perturb, severity and where scene arms run
        self.chain_list()  # validates chain_ids

    def _check_policy_options(self) -> None:
        opts = self.policy_options = dict(self.policy_options)
        if self.policy != "gevrm":
            if opts:
                key = next(iter(opts))
                raise ConfigError(
                    f"policy.{key}",
                    opts[key],
                    f"policy {self.policy!r} takes no settings (gevrm's closed loop does)",
                )
            return
        from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig

        known = {f.name for f in fields(GevrmPolicyConfig)} - {"device", "checkpoint"}
        for key in opts:
            if key not in known:
                raise ConfigError(
                    f"policy.{key}", opts[key], f"unknown gevrm setting (known: {', '.join(sorted(known))})"
                )
        if self.action_chunk != 1:  # one action_chunk: --action-chunk is the closed loop's chunk too
            if opts.get("action_chunk", self.action_chunk) != self.action_chunk:
                raise ConfigError(
                    "action_chunk", self.action_chunk, f"policy.action_chunk says {opts['action_chunk']}"
                )
            opts["action_chunk"], self.action_chunk = self.action_chunk, 1

    def chain_list(self) -> list[int]:
        """The chain indices evaluated: ``chain_ids`` ("13,40-59"), else the first ``chains``."""
        if self.chain_ids is None:
            return list(range(self.chains))
        ids: list[int] = []
        for part in str(self.chain_ids).replace(" ", "").split(","):
            lo, sep, hi = part.partition("-")
            try:
                a, b = int(lo), int(hi) if sep else int(lo)
            except ValueError:
                raise ConfigError("chain_ids", self.chain_ids, f"{part!r} is not N or N-M") from None
            if not 0 <= a <= b < NUM_SEQUENCES:
                raise ConfigError(
                    "chain_ids", self.chain_ids, f"{part!r}: ids are 0-{NUM_SEQUENCES - 1}, low-high"
                )
            ids += [i for i in range(a, b + 1) if i not in ids]
        return sorted(ids)

    def chain_pool(self) -> int:
        """How many of CALVIN's chains the indices refer to (``eval_chains(n)``)."""
        return NUM_SEQUENCES if self.chain_ids is not None else self.chains

    def arms(self) -> list[str]:
        """Arms in report order: clean first when it runs, then the perturbations (see evaluation.arms)."""
        return [a.name for a in arms_mod.arms(self.perturb, self.severity, self.paired, self.env)]


def _auto_device(policy: str) -> str:
    """cuda when a learned policy can have it, else cpu (the scripted, random and ws:// policies run no
    torch here, and their runs keep the key they had when the default was cpu)."""
    if policy in ("expert", "random") or policy.startswith(("ws://", "wss://")):
        return "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def policy_block(data: dict[str, Any]) -> dict[str, Any]:
    """A recipe's ``policy:`` mapping (``name``, ``checkpoint`` and gevrm's closed-loop settings), and the
    ``--set policy.…`` paths, onto :class:`EvalConfig`'s ``policy`` / ``checkpoint`` / ``policy_options``."""
    block = data.get("policy")
    if not isinstance(block, dict):
        return data
    out, block = dict(data), dict(block)
    out.pop("policy")
    if "name" in block:
        out["policy"] = block.pop("name")
    if "checkpoint" in block:
        out["checkpoint"] = block.pop("checkpoint")
    out["policy_options"] = {**(out.get("policy_options") or {}), **block}
    return out
