"""``--envs-per-worker K``: K environments stepped in lockstep in one process, one batched policy call per step.

Each of K slots owns an environment and a *member* policy (``policy.fork()``: its own episode state,
the weights shared) and runs the same ``worker.run_unit`` as the unbatched evaluation, in its own
thread. Whenever a slot's rollout asks its policy for an action, the request waits until every busy
slot has asked too; then the last to ask makes one call ``type(member).step_batch(members, obs,
instructions) -> (B, 7)`` (for GEVRM: one planner call for the slots due to re-plan, then one batched
policy forward) and hands each slot its row. A policy without ``step_batch`` is stepped row by row. The envs never run concurrently (the slots only
take turns around the batched call), so this is lockstep, not parallelism.

Results equal the unbatched run's: a chain's initial state, policy seed and perturbation seed come
from its index (``worker.seed_for``), each member keeps its own sampler seeded per chain, and which
slot runs which chain does not enter any result. The exceptions, documented: a policy that samples
with torch's *global* generator instead of the one ``seed()`` gives it (batched chains share it); a
learned policy's batched forward, equal to its one-row forwards up to float rounding (~1e-7) rather
than bit for bit (a batched plan's uint8 goal pixel can round to the neighbouring level, moving an
action by ~1e-4); and a policy error inside a batched call, which fails every chain of that batch.

With ``--workers N`` each worker process runs its own K slots over groups of units.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

GROUP_ROUNDS = 4  # units per worker task = K x this, so a worker refills slots inside its group
# Env construction is not thread-safe: the builtin env silences pybullet by swapping file descriptor 1,
# and two slots doing that at once leave stdout pointing at /dev/null. Slots build one at a time.
_BUILD_LOCK = threading.Lock()


def _build(cfg: Any, primary: Any) -> tuple[Any, Any]:
    from gevrm_cli.evaluation.envs import make_env

    with _BUILD_LOCK:
        return make_env(cfg), fork_policy(primary, cfg)


def fork_policy(policy: Any, cfg: Any) -> Any:
    """A member for one slot: ``policy.fork()`` when it has one, else a freshly loaded policy."""
    fork = getattr(policy, "fork", None)
    if callable(fork):
        return fork()
    from gevrm_cli.evaluation.policy_loader import load_policy

    return load_policy(cfg.policy, cfg.checkpoint, cfg.device, cfg.action_chunk, cfg.policy_options)


def step_members(
    members: Sequence[Any], obs: Sequence[dict[str, Any]], instructions: Sequence[str]
) -> list[Any]:
    """One action (or the exception) per member: one ``step_batch`` call if the members' class has it."""
    cls = type(members[0])
    batch = getattr(cls, "step_batch", None)
    if callable(batch) and all(type(m) is cls for m in members):
        try:
            out = np.asarray(batch(list(members), list(obs), list(instructions)), dtype=np.float64)
        except Exception as e:  # members may have advanced part-way: the whole batch fails (module doc)
            return [e] * len(members)
        if out.ndim != 2 or out.shape[0] != len(members):
            err = ValueError(f"{cls.__name__}.step_batch returned shape {out.shape} for {len(members)} rows")
            return [err] * len(members)
        return list(out)
    rows: list[Any] = []
    for m, o, lang in zip(members, obs, instructions):
        try:
            rows.append(m.step(o, lang))
        except Exception as e:
            rows.append(e)
    return rows


class _Batcher:
    """Gathers the action requests of the busy slots; the last one to arrive makes the batched call.

    No coordinator thread: with one fewer hand-off per step, lockstep costs little even when the OS is
    slow to wake threads (a loaded machine).
    """

    def __init__(self, slots: int) -> None:
        self.cv = threading.Condition()
        self.busy = set(range(slots))
        self.pending: dict[int, tuple[Any, dict[str, Any], str]] = {}
        self.answers: dict[int, Any] = {}
        self.calls = 0

    def request(self, slot: int, member: Any, obs: dict[str, Any], instruction: str) -> np.ndarray:
        with self.cv:
            self.pending[slot] = (member, obs, instruction)
        self._run_if_complete()
        with self.cv:
            self.cv.wait_for(lambda: slot in self.answers)
            answer = self.answers.pop(slot)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def leave(self, slot: int) -> None:
        with self.cv:
            self.busy.discard(slot)
        self._run_if_complete()  # the slots still busy may all be waiting for this one

    def _run_if_complete(self) -> None:
        with self.cv:
            if not self.pending or not self.busy <= self.pending.keys():
                return
            batch = sorted(self.pending.items())
            self.pending = {}  # every busy slot now waits for its answer: no other batch can start
        rows = step_members([b[1][0] for b in batch], [b[1][1] for b in batch], [b[1][2] for b in batch])
        with self.cv:
            self.calls += 1
            self.answers.update({slot: row for (slot, _), row in zip(batch, rows)})
            self.cv.notify_all()


class _SlotPolicy:
    """What a slot's rollout sees: its member policy, with ``step`` routed through the batcher."""

    def __init__(self, member: Any, slot: int, batcher: _Batcher) -> None:
        self.member, self.slot, self.batcher = member, slot, batcher

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        return self.batcher.request(self.slot, self.member, obs, instruction)

    def reset(self) -> None:
        self.member.reset()

    def __getattr__(self, name: str) -> Any:  # seed, bind, goal_frame, describe: the member's own
        return getattr(self.__dict__["member"], name)


def run_units(cfg: Any, units: Sequence[tuple[str, int]], on_result: Callable[[dict[str, Any]], None]) -> int:
    """Run ``units`` ((arm, chain) pairs) on ``cfg.envs_per_worker`` lockstep slots in this process.

    ``on_result(record)`` is called once per finished unit (from the slot threads, one at a time).
    Returns the number of batched policy calls.
    """
    from gevrm_cli.evaluation.policy_loader import load_policy, policy_identity
    from gevrm_cli.evaluation.store import config_key
    from gevrm_cli.evaluation.worker import run_unit

    key = config_key(cfg)
    primary = load_policy(cfg.policy, cfg.checkpoint, cfg.device, cfg.action_chunk, cfg.policy_options)
    ident = policy_identity(primary, cfg.policy, cfg.checkpoint, cfg.policy_options)
    k = max(1, min(cfg.envs_per_worker, len(units)))
    batcher = _Batcher(k)
    feed: Iterator[tuple[str, int]] = iter(list(units))
    feed_lock, result_lock = threading.Lock(), threading.Lock()
    fatal: list[BaseException] = []

    def work(slot: int) -> None:
        env = None
        try:
            # built in the slot's own thread: an EGL context belongs to the thread that made it
            env, member = _build(cfg, primary)
            while True:
                with feed_lock:
                    unit = None if fatal else next(feed, None)
                if unit is None:
                    return
                record = run_unit(cfg, *unit, env, _SlotPolicy(member, slot, batcher), ident, key)
                with result_lock:
                    on_result(record)
                if record.get("error") is not None:  # the env or the member may be broken: rebuild both
                    env.close()
                    env = None
                    env, member = _build(cfg, primary)
        except BaseException as e:  # a setup error (GevrmError) or a failed on_result: stop all slots
            with feed_lock:
                fatal.append(e)
        finally:
            if env is not None:
                env.close()
            batcher.leave(slot)

    threads = [threading.Thread(target=work, args=(s,), name=f"gevrm-slot{s}", daemon=True) for s in range(k)]
    for t in threads:
        t.start()
    try:
        for t in threads:
            t.join()
    finally:
        close = getattr(primary, "close", None)
        if callable(close):
            close()
    if fatal:
        raise fatal[0]
    return batcher.calls


def _group_star(args: tuple[dict[str, Any], list[tuple[str, int]]]) -> list[dict[str, Any]]:
    cfg_dict, units = args
    from gevrm_cli.config import from_dict
    from gevrm_cli.evaluation.config import EvalConfig

    records: list[dict[str, Any]] = []
    run_units(from_dict(EvalConfig, cfg_dict), [tuple(u) for u in units], records.append)
    return records


def run_lockstep(
    cfg: Any, todo: Sequence[tuple[str, int]], on_result: Callable[[dict[str, Any]], None]
) -> None:
    """``run_eval``'s driver for ``envs_per_worker > 1``: in this process, or in ``cfg.workers`` processes."""
    if cfg.workers <= 0:
        run_units(cfg, todo, on_result)
        return
    from gevrm_cli.config import to_dict

    size = cfg.envs_per_worker * GROUP_ROUNDS
    groups = [list(todo[i : i + size]) for i in range(0, len(todo), size)]
    cfg_dict = to_dict(cfg)
    ctx = mp.get_context("spawn")  # as runner: a fresh interpreter per worker
    with ctx.Pool(processes=min(cfg.workers, len(groups))) as pool:
        for records in pool.imap_unordered(_group_star, [(cfg_dict, g) for g in groups], chunksize=1):
            for record in records:
                on_result(record)


__all__ = ["GROUP_ROUNDS", "fork_policy", "run_lockstep", "run_units", "step_members"]
