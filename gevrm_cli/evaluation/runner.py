"""``run_eval``: the CALVIN long-horizon protocol over chains, arms (clean + perturbations), workers and ranks.

Every (arm, chain) unit is a pure function of the config, the chain index and the seed: the initial
state comes from CALVIN's chain list, the policy is seeded with ``seed_for(seed, chain)`` (the same for the
clean and the perturbed arm, so they are paired), the perturber with ``seed_for(seed, chain, kind)``.
That makes the result independent of ``--workers``, of torchrun sharding and of kill/``--resume``:
finished units are appended to ``chains*.jsonl`` as they finish and never rerun.

    cfg = EvalConfig(policy="expert", chains=10, perturb="rotation", paired=True, out=Path("runs/eval"))
    result = run_eval(cfg)            # result.report["arms"]["rotation"]["avg_len"]
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation import report as rep
from gevrm_cli.evaluation import robustness
from gevrm_cli.evaluation.rollout import ChainResult, run_chain
from gevrm_cli.evaluation.sequences import EP_LEN, NUM_SEQUENCES, eval_chains, sequences_sha256
from gevrm_cli.perturb import PERTURBATIONS as PERTURBATION_KINDS
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.utils import atomic_path, one_torch_thread, run_metadata, write_json

log = logging.getLogger(__name__)

PERTURB_CHOICES = ("none", *PERTURBATION_KINDS, "all")
# Fields that change what a chain does; a --resume must match them (chains/workers/out/video may change).
RESULT_FIELDS = (
    "policy", "checkpoint", "seed", "resample", "cameras", "env", "scene", "renderer", "static_size",
    "gripper_size", "button_bug", "ep_len", "calvin_root", "calvin_env_repo", "device", "action_chunk",
)  # fmt: skip


@dataclass
class EvalConfig:
    """Closed-loop evaluation on the CALVIN protocol (calvin.md §2)."""

    policy: str = "expert"
    """Policy name (expert, random, gevrm), module:Class, or ws://HOST:PORT (an openpi-protocol server)."""
    checkpoint: str | None = None
    """Checkpoint file/folder handed to the policy factory."""
    chains: int = NUM_SEQUENCES
    """Chains of 5 instructions: the first N of CALVIN's 1000 (the protocol uses 1000)."""
    chain_ids: str | None = None
    """Evaluate these chains of CALVIN's 1000 instead of the first N, e.g. "13,40-59" (rerun failures)."""
    seed: int = 0
    """Seeds the policy and the perturbations per chain (initial states are CALVIN's own)."""
    workers: int = 0
    """Worker processes (0 = run in this process). Results do not depend on it."""
    perturb: str = "none"
    """none, one of shift/rotation/color/occlusion/noise, a comma list, a+b compositions, module:fn, or all (= clean + each)."""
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
    see rollout.EvalEnv)."""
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
    calvin_env does, so turn_off_led from a lit LED takes two presses (calvin.md §3.9). Default false
    (HEAD's fixed logic): every figure in README and bench/README was measured with it, and the
    scripted expert's per-task success was established with it; set true for parity with calvin_env."""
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
    device: str = "cpu"
    """torch device for learned policies."""
    action_chunk: int = 1
    """ws:// policies: actions of each answered chunk executed open loop before the next query."""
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
        if self.action_chunk != 1 and not self.policy.startswith(("ws://", "wss://")):
            raise ConfigError("action_chunk", self.action_chunk, "applies to ws:// policies only")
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
        return [a.name for a in arms_mod.arms(self.perturb, self.severity, self.paired)]


@dataclass
class EvalResult:
    """What ``run_eval`` returns: the report (plain numbers) and where it was written."""

    report: dict[str, Any]
    out: Path
    results_json: Path | None
    results_md: Path | None
    complete: bool  # False on ranks > 0, which only ran their shard
    rank: int = 0
    world_size: int = 1
    ran: int = 0  # units run now (not loaded from a previous run)
    reused: int = 0
    errors: list[str] = field(default_factory=list)


def seed_for(seed: int, chain: int, kind: str | None = None) -> int:
    """A 32-bit seed for (seed, chain[, perturbation]) via numpy's SeedSequence (stable across versions)."""
    key = (chain,) if kind is None else (chain, 1 + PERTURBATION_KINDS.index(kind))
    return int(np.random.SeedSequence(entropy=seed, spawn_key=key).generate_state(1)[0])


def start_state_mismatches(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Chains whose arms saw different first observations (records without a hash are not compared,
    nor arms that perturb the scene itself: their first frame differs on purpose)."""
    by_chain: dict[int, dict[str, str]] = {}
    for r in recs:
        if r.get("start_hash") and not r.get("scene_perturb"):
            by_chain.setdefault(int(r["chain"]), {})[r["arm"]] = r["start_hash"]
    return [{"chain": c, "hashes": h} for c, h in sorted(by_chain.items()) if len(set(h.values())) > 1]


def config_key(cfg: EvalConfig) -> str:
    d = to_dict(cfg)
    keyed = {k: d[k] for k in RESULT_FIELDS} | arms_mod.key_extras(cfg.arms())  # extras: user fn sources
    keyed["weights"] = weights_sha256(cfg)  # a retrained policy at the same path is another run
    return hashlib.sha256(json.dumps(keyed, sort_keys=True).encode()).hexdigest()[:16]


def weights_sha256(cfg: EvalConfig) -> dict[str, str] | None:
    """{role: sha256} of the weights the checkpoint runs (policy, planner): resume is keyed on them."""
    from gevrm_cli.evaluation.policies import checkpoint_weights

    w = checkpoint_weights(cfg.checkpoint)
    return {role: v["sha256"] for role, v in w.items()} if w else None


# ----------------------------------------------------------------------------------------- one unit


_WORKER: dict[str, Any] = {}


def _make_env(cfg: EvalConfig) -> Any:
    if ":" in cfg.env:  # a plug-in env: one importlib call, like --policy module:Class
        import importlib

        module_name, _, attr = cfg.env.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as e:
            raise ConfigError("env", cfg.env, f"cannot load the env factory: {e}") from None
        return factory(cfg)
    if cfg.env == "calvin":
        from gevrm_cli.evaluation.calvin_env_adapter import make_calvin_env

        return make_calvin_env(cfg)
    from gevrm_cli.evaluation.rollout import BuiltinEvalEnv

    return BuiltinEvalEnv(
        cfg.scene, cfg.static_size, cfg.gripper_size, cfg.renderer, cfg.seed, bool(cfg.button_bug)
    )


def _state(cfg: EvalConfig) -> dict[str, Any]:
    """This process's env and policy, built once and reused across its units."""
    from gevrm_cli.evaluation.policies import load_policy, policy_identity

    key = config_key(cfg)
    if _WORKER.get("key") != key:
        _close_worker()
        policy = load_policy(cfg.policy, cfg.checkpoint, cfg.device, cfg.action_chunk)
        ident = policy_identity(policy, cfg.policy, cfg.checkpoint)  # hashes the checkpoint once per process
        _WORKER.update(key=key, env=None, policy=policy, policy_id=ident)
    if _WORKER["env"] is None:
        _WORKER["env"] = _make_env(cfg)
    return _WORKER


def _close_worker() -> None:
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()
    close = getattr(_WORKER.get("policy"), "close", None)
    if callable(close):  # a ws:// policy's connection
        close()
    _WORKER.clear()


def run_unit(
    cfg: EvalConfig, arm: str, chain: int, observer: Any = None, st: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Run (arm, chain) in this process and return its JSONL record.

    ``st`` ({env, policy, policy_id}): run on these instead of this process's own (a lockstep slot,
    `evaluation.lockstep`, which rebuilds them itself after a failed chain).
    """
    condition, tasks = eval_chains(cfg.chain_pool())[chain]
    own = st is None
    st = _state(cfg) if st is None else st
    policy_seed = seed_for(cfg.seed, chain)
    if own and "torch" in sys.modules:  # learned policies sample with torch's global generator
        sys.modules["torch"].manual_seed(policy_seed)
    perturber, perturb_seed, perturb_info = None, None, None
    if arm != "clean":
        perturber, perturb_seed, perturb_info = arms_mod.make_perturber(cfg, arm, chain)
    scene_info = arms_mod.prepare_scene(st["env"], cfg, arm, chain, condition)  # builtin env only
    video = None
    if cfg.video_dir is not None and cfg.chain_list().index(chain) < cfg.video_count:
        video = Path(cfg.video_dir) / f"{arm}_chain{chain:04d}.mp4"
    with one_torch_thread():
        res: ChainResult = run_chain(
            st["env"], st["policy"], chain, condition, tasks, arm=arm, perturber=perturber,
            perturb_seed=perturb_seed, policy_seed=policy_seed, ep_len=cfg.ep_len, cameras=cfg.cameras,
            video_path=video, observer=observer,
        )  # fmt: skip
    record = res.to_json()
    record["policy"] = st["policy_id"]
    try:
        record["env_info"] = st["env"].describe()
    except Exception as e:  # a dead env cannot describe itself; the next unit rebuilds it
        record["env_info"] = {"error": f"{type(e).__name__}: {e}"}
    if perturber is not None:
        record["perturb_resample"] = perturber.resample
    if perturb_info is not None:
        record["perturb"] = perturb_info
    if scene_info is not None:
        record["scene_perturb"] = scene_info
    if res.error is not None and own:
        _close_worker()  # the env may be in a bad state: rebuild for the next unit
    record["config_key"] = config_key(cfg)
    return record


def _unit_star(args: tuple[dict[str, Any], str, int]) -> dict[str, Any]:
    cfg_dict, arm, chain = args
    from gevrm_cli.config import from_dict

    return run_unit(from_dict(EvalConfig, cfg_dict), arm, chain)


# ----------------------------------------------------------------------------------------- files


def _read_jsonl(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """Records of a JSONL file and whether it ended cleanly (a kill can leave half a line)."""
    records, clean = [], True
    if not path.exists():
        return records, clean
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            clean = False
    return records, clean


def _load_done(out: Path, key: str) -> dict[tuple[str, int], dict[str, Any]]:
    done: dict[tuple[str, int], dict[str, Any]] = {}
    for path in sorted(out.glob("chains*.jsonl")):
        for r in _read_jsonl(path)[0]:
            if r.get("config_key") == key:
                done.setdefault((r["arm"], int(r["chain"])), r)
    return done


def _append(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _prepare_out(cfg: EvalConfig, own: Path, rank: int, world: int) -> None:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "eval_config.json"
    if cfg.overwrite:
        targets = [own] + ([saved, out / "results.json", out / "results.md"] if rank == 0 else [])
        if world == 1:
            targets += list(out.glob("chains*.jsonl"))
        for p in targets:
            if p.exists():
                p.unlink()
        return
    existing = _read_jsonl(own)[0] if own.exists() else []
    if existing and not cfg.resume:
        raise ConfigError(
            "--out",
            str(out),
            f"holds an earlier evaluation ({own.name}); pass --resume to continue it or --overwrite",
        )
    if cfg.resume and saved.exists():
        old = json.loads(saved.read_text())
        new = to_dict(cfg)
        diff = [k for k in RESULT_FIELDS if old.get(k) != new.get(k)]
        if "weights_sha256" in old and old["weights_sha256"] != weights_sha256(cfg):
            raise ConfigError(
                "--checkpoint", cfg.checkpoint,
                f"its weights differ from those of the run in {out} (sha256 {old['weights_sha256']} now "
                f"{weights_sha256(cfg)}): retrained? use another --out",
            )  # fmt: skip
        if diff:
            k = diff[0]
            raise ConfigError(
                k, new.get(k), f"differs from the run in {out} ({old.get(k)!r}); use another --out"
            )
    records, clean = _read_jsonl(own)
    if not clean:  # drop the half-written last line so appended records start on a fresh line
        with atomic_path(own) as tmp:
            tmp.write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records))


def _meta(cfg: EvalConfig, chains: list[int], recs: list[dict[str, Any]]) -> dict[str, Any]:
    from gevrm_cli.evaluation.policies import checkpoint_sha256, checkpoint_weights

    env_infos = [r.get("env_info", {}) for r in recs]
    infos = {json.dumps(e, sort_keys=True) for e in env_infos}
    first = env_infos[0] if env_infos else {}
    policy = next((r["policy"] for r in recs if r.get("policy")), None) or {
        "name": cfg.policy,
        "checkpoint": cfg.checkpoint,
        "checkpoint_sha256": checkpoint_sha256(cfg.checkpoint),
        "weights": checkpoint_weights(cfg.checkpoint),
    }
    return {
        **run_metadata(),
        "policy": policy,
        "env": first,
        "env_consistent": len(infos) <= 1,
        "seed": cfg.seed,
        "chains": len(chains),
        "chain_indices": chains,
        "sequences_sha256": sequences_sha256(eval_chains(NUM_SEQUENCES)),
        "chain_ids": cfg.chain_ids,
        "chain_source": "--chain-ids of CALVIN get_sequences(1000)"
        if cfg.chain_ids is not None
        else "first N of CALVIN get_sequences(1000)"
        if cfg.chains <= NUM_SEQUENCES
        else "get_sequences(N)",
        "start_state_sha256": [
            next((r.get("start_hash") for r in recs if r["chain"] == c), None) for c in chains
        ],
        "start_state_check": "sha256 of each chain's first observation (images, robot_obs, scene_obs), "
        "equal across arms",
        "ep_len": cfg.ep_len,
        "instruction_rule": "CALVIN validation annotation [0] per task",
        "perturbed_cameras": list(cfg.cameras),
        "perturbations": _perturbation_ranges(),
        "severity": cfg.severity,
        "arm_specs": arms_mod.describe(cfg.arms()),
        "resample": cfg.resample,
        "config": to_dict(cfg),
    }


def _perturbation_ranges() -> dict[str, Any]:
    """The severity constants of gevrm_cli.perturb, so a result names exactly what was applied."""
    try:
        from gevrm_cli import perturb
    except ImportError:
        return {}
    names = (
        "MAX_SHIFT",
        "MAX_ROTATION",
        "MAX_COLOR_FACTOR",
        "BLOCK_SIDE",
        "REFERENCE_SIZE",
        "DEFAULT_RESAMPLE",
        "SEVERITY_LEVELS",
        "PAPER_LEVEL",
    )
    return {n.lower(): getattr(perturb, n) for n in names if hasattr(perturb, n)}


def _shard_env() -> tuple[int, int]:
    try:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise ConfigError("RANK/WORLD_SIZE", os.environ.get("RANK"), "must be integers") from None
    if world < 1 or not 0 <= rank < world:
        raise ConfigError("RANK", rank, f"must be in [0, WORLD_SIZE={world})")
    return rank, world


# ----------------------------------------------------------------------------------------- driver


def run_eval(cfg: EvalConfig, progress: Progress | None = None, observer: Any = None) -> EvalResult:
    """Evaluate ``cfg.policy`` on ``cfg.chains`` CALVIN chains for every arm; write and return the report.

    ``observer`` (a live rerun logger, see ``run_chain``) needs the chains in this process.
    """
    progress = ensure(progress)
    if observer is not None and cfg.workers > 0:
        raise ConfigError(
            "--workers",
            cfg.workers,
            "a live recording (--rerun) runs chains in this process: use --workers 0",
        )
    if observer is not None and cfg.envs_per_worker > 1:
        raise ConfigError(
            "--envs-per-worker", cfg.envs_per_worker, "a live recording (--rerun) runs one env: use 1"
        )
    rank, world = _shard_env()
    reference = robustness.load_reference(cfg.relative_to) if cfg.relative_to else None
    out = Path(cfg.out)
    own = out / ("chains.jsonl" if world == 1 else f"chains.rank{rank}.jsonl")
    _prepare_out(cfg, own, rank, world)
    if rank == 0:
        write_json(out / "eval_config.json", {**to_dict(cfg), "weights_sha256": weights_sha256(cfg)})
    arms = cfg.arms()
    key = config_key(cfg)
    all_chains = cfg.chain_list()
    mine = [c for i, c in enumerate(all_chains) if i % world == rank]
    units = [(a, c) for c in mine for a in arms]  # chain-major: a killed run leaves paired arms together
    done = _load_done(out, key)
    todo = [u for u in units if u not in done]
    reused = len(units) - len(todo)
    progress.start(len(units), f"eval {cfg.policy} ({', '.join(arms)})")
    if reused:
        progress.advance(reused)
        progress.log(f"resuming: {reused} of {len(units)} chains already in {out}")
    mine_done = {u: done[u] for u in units if u in done}

    def on_result(record: dict[str, Any]) -> None:
        _append(own, record)
        mine_done[(record["arm"], record["chain"])] = record
        lens = [r["completed"] for (a, _), r in mine_done.items() if a == arms[0]]
        errs = sum(1 for r in mine_done.values() if r.get("error"))
        progress.advance(1, avg_len=float(np.mean(lens)) if lens else 0.0, errors=errs)

    if todo and cfg.envs_per_worker > 1:
        from gevrm_cli.evaluation.lockstep import run_lockstep

        run_lockstep(cfg, todo, on_result)
    elif todo and cfg.workers > 0:
        cfg_dict = to_dict(cfg)
        ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no forked pybullet or torch state
        with ctx.Pool(processes=min(cfg.workers, len(todo))) as pool:
            for record in pool.imap_unordered(_unit_star, [(cfg_dict, a, c) for a, c in todo], chunksize=1):
                on_result(record)
    elif todo:
        try:
            for a, c in todo:
                on_result(run_unit(cfg, a, c, observer))
        finally:
            _close_worker()

    errors = sorted({r["error"] for r in mine_done.values() if r.get("error")})
    if rank != 0:
        recs = list(mine_done.values())
        # No run metadata here (it imports torch and rerun just for their versions): rank 0 writes it.
        partial = rep.build_report(
            recs, arms, {"policy": {"name": cfg.policy}, "ep_len": cfg.ep_len, "chains": len(mine)}
        )
        return EvalResult(partial, out, None, None, False, rank, world, len(todo), reused, errors)

    expected = {(a, c) for c in all_chains for a in arms}
    records = _load_done(out, key) if world > 1 else dict(mine_done)
    deadline = time.monotonic() + cfg.shard_wait_s
    while world > 1 and not expected <= set(records):
        if time.monotonic() > deadline:
            missing = len(expected - set(records))
            raise ConfigError(
                "WORLD_SIZE", world, f"rank 0 waited {cfg.shard_wait_s:.0f}s; {missing} chains missing"
            )
        time.sleep(0.25)
        records = _load_done(out, key)
    recs = [records[u] for u in sorted(expected, key=lambda u: (u[1], arms.index(u[0])))]
    report = rep.build_report(recs, arms, _meta(cfg, all_chains, recs))
    robustness.attach(report, reference, cfg.relative_to, out)  # severity table, scores, curve PNG
    mismatched = start_state_mismatches(recs)
    if mismatched:
        report["start_state_mismatch"] = mismatched
    results_json = write_json(out / "results.json", report)
    if mismatched:
        c = mismatched[0]
        raise GevrmError(
            f"{results_json}: the arms of {len(mismatched)} chain(s) started from different states (chain "
            f"{c['chain']}: {c['hashes']}); the paired comparison is invalid (env_info in chains.jsonl says what ran)"
        )
    results_md = out / "results.md"
    with atomic_path(results_md) as tmp:
        tmp.write_text(rep.markdown(report))
    errors = sorted({r["error"] for r in recs if r.get("error")})
    return EvalResult(report, out, results_json, results_md, True, rank, world, len(todo), reused, errors)


def replace(cfg: EvalConfig, **changes: Any) -> EvalConfig:
    """``dataclasses.replace`` that re-validates (used by the CLI and the benchmark)."""
    return dataclasses.replace(cfg, **changes)
