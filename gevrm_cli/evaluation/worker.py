"""One (arm, chain) unit of an evaluation, and the `Worker` that runs units in one process.

A unit is a pure function of the config, the chain index and the seed: the initial state comes from
CALVIN's chain list, the policy is seeded with ``seed_for(seed, chain)`` (the same for the clean and the
perturbed arm, so they are paired), the perturber with ``seed_for(seed, chain, kind)``. A `Worker`
builds its env and policy on first use and keeps them across units (rebuilt after a failed chain); a
``--workers`` pool gets one `Worker` through its initializer, so no unit rebuilds anything.

    worker = Worker(cfg, key=config_key(cfg))
    record = worker.run("rotation", 13)    # one JSONL record
    worker.close()
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation import chain_axes
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.evaluation.envs import EvalEnv, make_env
from gevrm_cli.evaluation.rollout import ChainResult, run_chain
from gevrm_cli.evaluation.sequences import eval_chains

if TYPE_CHECKING:
    from gevrm_cli.evaluation.policy_loader import Policy
from gevrm_cli.perturb import PERTURBATIONS as PERTURBATION_KINDS
from gevrm_cli.utils import one_torch_thread


def seed_for(seed: int, chain: int, kind: str | None = None) -> int:
    """A 32-bit seed for (seed, chain[, perturbation]) via numpy's SeedSequence (stable across versions)."""
    key = (chain,) if kind is None else (chain, 1 + PERTURBATION_KINDS.index(kind))
    return int(np.random.SeedSequence(entropy=seed, spawn_key=key).generate_state(1)[0])


def run_unit(
    cfg: EvalConfig,
    arm: str,
    chain: int,
    env: EvalEnv,
    policy: Policy,
    policy_id: dict[str, Any],
    key: str,
    observer: Any = None,
) -> dict[str, Any]:
    """Run (arm, chain) on ``env`` and ``policy`` and return its JSONL record (``key``: its config_key)."""
    condition, tasks = eval_chains(cfg.chain_pool())[chain]
    perturber, perturb_seed, perturb_info = None, None, None
    if arm != "clean":
        perturber, perturb_seed, perturb_info = arms_mod.make_perturber(cfg, arm, chain)
    scene_info = arms_mod.prepare_scene(env, cfg, arm, chain, condition)  # builtin env only
    edit, start_info = chain_axes.prepare_start(cfg, arm, chain, condition, tasks)
    if start_info is not None:  # also when this chain's swap is empty: the arm needs it on every chain
        check_edit_support(env, cfg, arm)
    plan = chain_axes.subtask_plan(cfg, arm, chain, condition, tasks, start_info)
    video = None
    if cfg.video_dir is not None and cfg.chain_list().index(chain) < cfg.video_count:
        video = Path(cfg.video_dir) / f"{arm}_chain{chain:04d}.mp4"
    with one_torch_thread():
        res: ChainResult = run_chain(
            env, policy, chain, condition, tasks, arm=arm, perturber=perturber, perturb_seed=perturb_seed,
            policy_seed=seed_for(cfg.seed, chain), ep_len=cfg.ep_len, cameras=cfg.cameras,
            video_path=video, observer=observer, edit=edit, plan=plan,
        )  # fmt: skip
    record = res.to_json()
    record["policy"] = policy_id
    try:
        record["env_info"] = env.describe()
    except Exception as e:  # a dead env cannot describe itself; the caller rebuilds it
        record["env_info"] = {"error": f"{type(e).__name__}: {e}"}
    if perturber is not None:
        record["perturb_resample"] = perturber.resample
    if perturb_info is not None:
        record["perturb"] = perturb_info
    if scene_info is not None:
        record["scene_perturb"] = scene_info
    if start_info is not None:  # filled in by the reset: the joints and the permutation that ran
        record["start_perturb"] = start_info
        record["start_perturbed"] = chain_axes.start_perturbed(arm)
    record["config_key"] = key
    return record


def check_edit_support(env: EvalEnv, cfg: EvalConfig, arm: str) -> None:
    """Refuse, in one line, a start-state arm on an env whose ``reset_to`` takes no ``edit=``."""
    import inspect

    try:
        params = inspect.signature(env.reset_to).parameters
    except (TypeError, ValueError):
        params = {}
    if "edit" not in params and not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        from gevrm_cli.errors import ConfigError

        raise ConfigError(
            "perturb", arm, f"--env {cfg.env}: its reset_to(condition) takes no edit= (robot-init and "
            "object-swap need reset_to(condition, edit=fn); --env builtin and calvin have it)",
        )  # fmt: skip


class Worker:
    """One process's env and policy for ``cfg``, built on first use and reused across its units.

    Pickles as its config and key only (what a spawned pool process needs to build its own).
    """

    def __init__(self, cfg: EvalConfig, key: str) -> None:
        self.cfg, self.key = cfg, key
        self.env: EvalEnv | None = None
        self.policy: Policy | None = None
        self.policy_id: dict[str, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"cfg": self.cfg, "key": self.key}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.cfg, self.key = state["cfg"], state["key"]
        self.env, self.policy, self.policy_id = None, None, None

    def _build(self) -> None:
        from gevrm_cli.evaluation.policy_loader import load_policy, policy_identity

        cfg = self.cfg
        if self.policy is None:
            self.policy = load_policy(
                cfg.policy, cfg.checkpoint, cfg.device, cfg.action_chunk, cfg.policy_options
            )
            # hashes the checkpoint: once per process
            self.policy_id = policy_identity(self.policy, cfg.policy, cfg.checkpoint, cfg.policy_options)
        if self.env is None:
            self.env = make_env(cfg)

    def run(self, arm: str, chain: int, observer: Any = None) -> dict[str, Any]:
        """Run (arm, chain) here; after a failed chain the env and policy are rebuilt for the next."""
        self._build()
        if "torch" in sys.modules:  # learned policies sample with torch's global generator
            sys.modules["torch"].manual_seed(seed_for(self.cfg.seed, chain))
        assert self.env is not None and self.policy_id is not None  # set by _build (internal invariant)
        record = run_unit(self.cfg, arm, chain, self.env, self.policy, self.policy_id, self.key, observer)
        if record["error"] is not None:
            self.close()  # the env may be in a bad state
        return record

    def close(self) -> None:
        """Close the env and the policy's connection; the next ``run`` builds new ones."""
        env, self.env = self.env, None
        if env is not None:
            env.close()
        policy, self.policy, self.policy_id = self.policy, None, None
        close = getattr(policy, "close", None)
        if callable(close):  # a ws:// policy's connection
            close()


# ----------------------------------------------------------------------------------------- a pool

_pool_worker: Worker | None = None  # this pool process's Worker, set once by the initializer


def install(worker: Worker) -> None:
    """Pool initializer: keep ``worker`` for every unit this process runs."""
    global _pool_worker
    _pool_worker = worker


def run_installed(unit: tuple[str, int]) -> dict[str, Any]:
    """Pool task: run ``(arm, chain)`` on this process's installed Worker."""
    if _pool_worker is None:
        raise RuntimeError("run_installed called outside a pool started with initializer=install")
    return _pool_worker.run(*unit)
