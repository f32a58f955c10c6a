"""``run_eval``: the CALVIN long-horizon protocol over chains, arms (clean + perturbations), workers and ranks.

Each (arm, chain) unit is a pure function of the config, the chain index and the seed
(`evaluation.worker`), which makes the result independent of ``--workers``, of ``--envs-per-worker``,
of torchrun sharding and of kill/``--resume``: finished units are appended to ``chains*.jsonl`` as they
finish and never rerun (`evaluation.store`). This module orchestrates: it shards the units over ranks,
runs them here, in a pool of `Worker` processes or on lockstep slots, and writes the report.

    cfg = EvalConfig(policy="expert", chains=10, perturb="rotation", paired=True, out=Path("runs/eval"))
    result = run_eval(cfg)            # result.report["arms"]["rotation"]["avg_len"]
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation import probes, robustness
from gevrm_cli.evaluation import report as rep
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.evaluation.image_use import NOT_RUN, blind_arms, visual_only
from gevrm_cli.evaluation.sequences import NUM_SEQUENCES, eval_chains, sequences_sha256
from gevrm_cli.evaluation.store import ChainStore, config_key, start_state_mismatches
from gevrm_cli.evaluation.worker import Worker, install, run_installed
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.utils import atomic_path, run_metadata, write_json

log = logging.getLogger(__name__)

__all__ = ["EvalConfig", "EvalResult", "run_eval"]


@dataclass(kw_only=True)  # ten fields: built by name only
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
    store = ChainStore(out, rank, world)
    store.prepare(cfg)
    if rank == 0:
        store.save_config(cfg)
    arms = cfg.arms()
    skipped = _blind_arms(cfg, arms)
    arms = [a for a in arms if a not in skipped]
    key = config_key(cfg)
    all_chains = cfg.chain_list()
    mine = [c for i, c in enumerate(all_chains) if i % world == rank]
    units = [(a, c) for c in mine for a in arms]  # chain-major: a killed run leaves paired arms together
    done = store.load(key)
    todo = [u for u in units if u not in done]
    reused = len(units) - len(todo)
    progress.start(len(units), f"eval {cfg.policy} ({', '.join(arms)})")
    if reused:
        progress.advance(reused)
        progress.log(f"resuming: {reused} of {len(units)} chains already in {out}")
    mine_done = {u: done[u] for u in units if u in done}

    def on_result(record: dict[str, Any]) -> None:
        store.append(record)
        mine_done[(record["arm"], record["chain"])] = record
        lens = [r["completed"] for (a, _), r in mine_done.items() if a == arms[0]]
        errs = sum(1 for r in mine_done.values() if r.get("error"))
        progress.advance(1, avg_len=float(np.mean(lens)) if lens else 0.0, errors=errs)

    if todo:
        _run_units(cfg, key, todo, on_result, observer)

    if rank != 0:
        recs = list(mine_done.values())
        errors = sorted({r["error"] for r in recs if r.get("error")})
        # No run metadata here (it imports torch and rerun just for their versions): rank 0 writes it.
        partial = rep.build_report(
            recs, arms, {"policy": {"name": cfg.policy}, "ep_len": cfg.ep_len, "chains": len(mine)}
        )
        return EvalResult(
            report=partial,
            out=out,
            results_json=None,
            results_md=None,
            complete=False,
            rank=rank,
            world_size=world,
            ran=len(todo),
            reused=reused,
            errors=errors,
        )

    expected = {(a, c) for c in all_chains for a in arms}
    records = _wait_for_ranks(store, key, expected, cfg.shard_wait_s) if world > 1 else mine_done
    recs = [records[u] for u in sorted(expected, key=lambda u: (u[1], arms.index(u[0])))]
    report = rep.build_report(recs, arms, _meta(cfg, all_chains, recs))
    if skipped:
        report["skipped_arms"] = skipped
    report.update(probes.section(recs, arms, report["meta"]["policy"], rep.wilson))  # listen? remember?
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
    return EvalResult(
        report=report,
        out=out,
        results_json=results_json,
        results_md=results_md,
        complete=True,
        rank=rank,
        world_size=world,
        ran=len(todo),
        reused=reused,
        errors=errors,
    )


def _blind_arms(cfg: EvalConfig, arms: list[str]) -> dict[str, str]:
    """``--perturb profile``: the visual arms a policy that reads no images would run for nothing
    (`evaluation.image_use`), with why; the policy is built once here to ask its ``describe()``."""
    if str(cfg.perturb).strip().lower() != arms_mod.PROFILE or not any(visual_only(a) for a in arms):
        return {}
    from gevrm_cli.evaluation.policy_loader import load_policy, policy_identity

    # on CPU: the parent process need not hold a GPU context while the workers run
    policy = load_policy(cfg.policy, cfg.checkpoint, "cpu", cfg.action_chunk, cfg.policy_options)
    ident = policy_identity(policy, cfg.policy, cfg.checkpoint, cfg.policy_options)
    close = getattr(policy, "close", None)
    if callable(close):  # a ws:// connection
        close()
    return {a: NOT_RUN for a in blind_arms(arms, ident)}


def _run_units(
    cfg: EvalConfig,
    key: str,
    todo: list[tuple[str, int]],
    on_result: Callable[[dict[str, Any]], None],
    observer: Any,
) -> None:
    """Run ``todo`` on lockstep slots, in a pool of ``cfg.workers`` processes, or here, one by one."""
    if cfg.envs_per_worker > 1:
        from gevrm_cli.evaluation.lockstep import run_lockstep

        run_lockstep(cfg, todo, on_result)
    elif cfg.workers > 0:
        ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no forked pybullet or torch state
        procs = min(cfg.workers, len(todo))
        with ctx.Pool(processes=procs, initializer=install, initargs=(Worker(cfg, key),)) as pool:
            for record in pool.imap_unordered(run_installed, todo, chunksize=1):
                on_result(record)
    else:
        worker = Worker(cfg, key)
        try:
            for arm, chain in todo:
                on_result(worker.run(arm, chain, observer))
        finally:
            worker.close()


def _wait_for_ranks(
    store: ChainStore, key: str, expected: set[tuple[str, int]], wait_s: float
) -> dict[tuple[str, int], dict[str, Any]]:
    """Rank 0 under torchrun: every rank's records, once all ``expected`` units are on disk."""
    deadline = time.monotonic() + wait_s
    records = store.load(key)
    while not expected <= set(records):
        if time.monotonic() > deadline:
            missing = len(expected - set(records))
            raise ConfigError(
                "WORLD_SIZE", store.world, f"rank 0 waited {wait_s:.0f}s; {missing} chains missing"
            )
        time.sleep(0.25)
        records = store.load(key)
    return records


def _meta(cfg: EvalConfig, chains: list[int], recs: list[dict[str, Any]]) -> dict[str, Any]:
    from gevrm_cli.evaluation.policy_loader import checkpoint_sha256, checkpoint_weights

    env_infos = [r.get("env_info", {}) for r in recs]
    infos = {json.dumps(e, sort_keys=True) for e in env_infos}
    first = env_infos[0] if env_infos else {}
    policy = next((r["policy"] for r in recs if r.get("policy")), None) or {
        "name": cfg.policy,
        "checkpoint": cfg.checkpoint,
        "checkpoint_sha256": checkpoint_sha256(cfg.checkpoint),
        "weights": checkpoint_weights(cfg.checkpoint, cfg.policy_options),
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
        "instruction_rule": "CALVIN validation annotation [0] per task (instruction arms: evaluation.language, "
        "the given instruction per subtask in chains.jsonl)",
        "perturbed_cameras": list(cfg.cameras),
        "perturbations": _perturbation_ranges(),
        "axes": _axis_levels(),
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


def _axis_levels() -> dict[str, Any]:
    """The levels of the start-state and instruction axes, so a result names exactly what was applied."""
    from gevrm_cli.evaluation import language, start_perturb

    return {
        "robot-init": {
            "levels_tcp_offset_m_joint_noise_rad": start_perturb.ROBOT_INIT_LEVELS,
            "elevation_deg": start_perturb.ELEVATION_DEG,
            "paper_level": start_perturb.PAPER_EQUIVALENT,
        },
        "instruction": {"levels": list(language.KINDS), "paper_level": language.PAPER_EQUIVALENT},
        "object-swap": {
            "levels": None,
            "rule": "a permutation of the blocks' places keeping the chain feasible",
        },
        "profile_levels": arms_mod.PROFILE_LEVELS,
    }


def _shard_env() -> tuple[int, int]:
    try:
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise ConfigError("RANK/WORLD_SIZE", os.environ.get("RANK"), "must be integers") from None
    if world < 1 or not 0 <= rank < world:
        raise ConfigError("RANK", rank, f"must be in [0, WORLD_SIZE={world})")
    return rank, world
