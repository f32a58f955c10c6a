"""The demo's stage engine: each stage is one `gevrm` command in a child process, run when its
upstream stages are done, several at once when the CPU budget allows, and reused only when nothing
it depends on changed.

A stage's cache key hashes its command line, the bytes of its input files (training and eval recipes)
and the output digests of its upstream stages, so an edited recipe or a retrained upstream stage
reruns everything downstream of it instead of silently reusing stale results. ``RUN/stages/<name>.json``
records the key of a finished stage; ``<name>.started.json`` the key of one that was started, so a
killed stage is resumed (``--resume``) only when it would compute the same thing, else started
afresh (``--overwrite``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from gevrm_cli.errors import GevrmError
from gevrm_cli.utils import write_json

log = logging.getLogger(__name__)

# Outputs up to this size are hashed by content; larger ones (datasets) by size and mtime, which
# changes whenever a stage rewrites them (every writer here renames a temporary file into place).
CONTENT_HASH_LIMIT = 64 << 20


@dataclass
class Stage:
    name: str
    argv: list[str]
    """Arguments after `gevrm` (paths relative to the run folder)."""
    outputs: list[str]
    """Paths (relative to the run folder) that must exist for the stage to count as done."""
    description: str = ""
    resume_dir: str | None = None
    """A training output folder: its checkpoints/last is resumed when the key is unchanged."""
    after: tuple[str, ...] = ()
    """Upstream stages: this one starts when they are done, and reruns when their outputs change."""
    inputs: tuple[str, ...] = ()
    """Files (absolute or run-relative) whose bytes are part of the cache key: training and eval recipes."""
    cpus: int = 1
    """CPU cores the stage keeps busy (its --workers, or its torch threads)."""
    resumable: bool = False
    """The command takes --resume/--overwrite (collect, eval): the engine appends the right one."""


@dataclass
class StageResult:
    name: str
    command: str
    seconds: float
    status: str  # "done" | "reused" | "failed" | "interrupted"
    log: str
    returncode: int = 0
    reason: str = ""
    """Why a stage that had run before was run again (empty when it ran for the first time)."""


@dataclass
class DemoResult:
    run_dir: Path
    stages: list[StageResult] = field(default_factory=list)
    seconds: float = 0.0


class StageFailedError(GevrmError):
    def __init__(self, stage: str, log_path: Path, code: int, tail: str) -> None:
        super().__init__(f"{log_path}: demo stage {stage!r} failed (exit {code}); last lines: {tail}")


class StageInterruptedError(GevrmError):
    def __init__(self, run_dir: Path, when: str, signum: int) -> None:
        self.signum = signum
        self.exit_code = 128 + signum  # what a shell reports for a process ended by that signal
        name = signal.Signals(signum).name
        super().__init__(f"{run_dir}: demo interrupted by {name} {when}; rerun the same command to resume")


def command_line(stage: Stage) -> str:
    return "gevrm " + shlex.join(stage.argv)


# --------------------------------------------------------------------------- cache keys


def _file_digest(path: Path) -> str:
    st = path.stat()
    if st.st_size > CONTENT_HASH_LIMIT:
        return f"size={st.st_size},mtime_ns={st.st_mtime_ns}"
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def outputs_digest(run_dir: Path, outputs: Sequence[str]) -> str:
    """One digest of a stage's outputs (files, or folders walked in sorted order, symlinks resolved)."""
    h = hashlib.sha256()
    for o in outputs:
        p = (run_dir / o).resolve()
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        for q in files:
            h.update(f"{o}:{q.relative_to(p) if p.is_dir() else ''}:{_file_digest(q)}\n".encode())
    return h.hexdigest()


def stage_key(run_dir: Path, stage: Stage, upstream: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """The cache key of ``stage`` and what went into it (recorded next to it, to explain a rerun)."""
    parts: dict[str, Any] = {
        "command": command_line(stage),
        "inputs": {i: _file_digest(_abs(run_dir, i)) for i in stage.inputs},
        "upstream": {u: upstream[u]["outputs_digest"] for u in stage.after},
    }
    key = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    return key, parts


def _abs(run_dir: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else run_dir / q


def _marker(run_dir: Path, name: str, suffix: str = "") -> Path:
    return run_dir / "stages" / f"{name}{suffix}.json"


def _read(p: Path) -> dict[str, Any] | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def why_stale(
    rec: dict[str, Any] | None, key: str, parts: dict[str, Any], run_dir: Path, stage: Stage
) -> str:
    """Empty when the finished stage ``rec`` can be reused; else the reason in a few words."""
    if rec is None:
        return "not run yet"
    if not all((run_dir / o).exists() for o in stage.outputs):
        return "outputs missing"
    if rec.get("key") == key:
        return ""
    old = rec.get("parts") or {}
    if old.get("command") != parts["command"]:
        return "command changed"
    changed = [i for i, d in parts["inputs"].items() if (old.get("inputs") or {}).get(i) != d]
    if changed:
        return "changed input: " + ", ".join(Path(i).name for i in changed)
    ups = [u for u, d in parts["upstream"].items() if (old.get("upstream") or {}).get(u) != d]
    return ("upstream rerun: " + ", ".join(ups)) if ups else "recorded by another gevrm version"


# --------------------------------------------------------------------------- running


@dataclass
class _Running:
    stage: Stage
    proc: subprocess.Popen[bytes]
    logf: IO[str]
    t0: float
    key: str
    parts: dict[str, Any]
    reason: str


def run_stages(
    run_dir: Path,
    stages: list[Stage],
    on_stage: Callable[[Stage, str, float], None] | None = None,
    env: dict[str, str] | None = None,
    launcher: Sequence[str] | None = None,
    cpus: int = 1,
) -> DemoResult:
    """Run (or reuse) the stages: in plan order with ``cpus=1``, else each as soon as its upstream
    stages are done and enough of the ``cpus`` cores are free (earlier stages first).

    Each stage is a child process group that dies with the demo: SIGTERM, SIGHUP or SIGINT to the
    demo stops the running stages (and their workers) and raises StageInterruptedError; a SIGKILL of
    the demo reaches them through their parent-death signal. The first failure stops the other
    running stages (they resume on the next run) and raises StageFailedError with its log tail.
    ``launcher`` is the command the stage arguments follow (default: this Python's ``-m gevrm_cli``).
    """
    names = [s.name for s in stages]
    for s in stages:
        missing = [u for u in s.after if u not in names[: names.index(s.name)]]
        if missing:
            raise GevrmError(f"demo stage {s.name!r}: upstream {missing} not planned before it")
    for sub in ("stages", "logs"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    prefix = list(launcher) if launcher is not None else [sys.executable, "-m", "gevrm_cli"]
    sched = _Scheduler(run_dir, stages, on_stage, env, prefix, cpus)
    t_all = time.perf_counter()
    with _stop_signals() as stop:
        try:
            sched.run(stop)
        finally:
            sched.kill_running()  # an unexpected error here: do not leave stages behind
        if sched.pending:  # only when an upstream stage is missing from the plan (checked above)
            raise GevrmError(f"demo stages never became ready: {[s.name for s in sched.pending]}")
        stop.raise_if_stopped(run_dir, "after the last stage")
    result = sched.result
    order = {n: i for i, n in enumerate(names)}
    result.stages.sort(key=lambda s: order.get(s.name, len(order)))
    result.seconds = time.perf_counter() - t_all
    return result


class _Scheduler:
    """One ``run_stages`` call's stages, pending, running and finished, and what they reported."""

    def __init__(
        self,
        run_dir: Path,
        stages: list[Stage],
        on_stage: Callable[[Stage, str, float], None] | None,
        env: dict[str, str] | None,
        prefix: list[str],
        cpus: int,
    ) -> None:
        self.run_dir, self.on_stage, self.env, self.prefix, self.cpus = run_dir, on_stage, env, prefix, cpus
        self.result = DemoResult(run_dir)
        self.finished: dict[str, dict[str, Any]] = {}
        self.pending = list(stages)
        self.running: dict[str, _Running] = {}
        self.concurrent = cpus > 1  # else strictly in plan order

    def run(self, stop: _StopSignals) -> None:
        """Start, reuse and reap stages until none is left, the plan is stuck, or a stage fails."""
        while self.pending or self.running:
            if stop.signum is not None:
                what = (
                    f"during stage {', '.join(repr(n) for n in self.running)} (stage stopped)"
                    if self.running
                    else "before stage " + repr(self.pending[0].name)
                )
                self.stop_all(stop.signum)
                stop.raise_if_stopped(self.run_dir, what)
            st = self.next_ready()
            if st is not None:
                self.pending.remove(st)
                self.start_or_reuse(st)
                continue
            if not self.running:
                break
            time.sleep(0.1)
            self.reap(stop)

    def next_ready(self) -> Stage | None:
        free = self.cpus - sum(r.stage.cpus for r in self.running.values())
        for st in self.pending:
            if all(u in self.finished for u in st.after) and (st.cpus <= free or not self.running):
                return st
            if not self.concurrent:
                return None  # strictly in plan order
        return None

    def start_or_reuse(self, st: Stage) -> None:
        """Reuse ``st``'s finished record when its key is unchanged, else launch it."""
        key, parts = stage_key(self.run_dir, st, self.finished)
        rec = _read(_marker(self.run_dir, st.name))
        reason = why_stale(rec, key, parts, self.run_dir, st)
        if not reason and rec is not None:
            self.finished[st.name] = rec
            self.result.stages.append(
                StageResult(st.name, rec.get("command", command_line(st)), float(rec["seconds"]),
                            "reused", str(self.run_dir / "logs" / f"{st.name}.log"))
            )  # fmt: skip
            if self.on_stage:
                self.on_stage(st, "reused", float(rec["seconds"]))
        else:
            self.launch(st, key, parts, "" if rec is None else reason)

    def launch(self, st: Stage, key: str, parts: dict[str, Any], reason: str) -> None:
        from gevrm_cli.children import spawn_child

        run_dir = self.run_dir
        started = _read(_marker(run_dir, st.name, ".started"))
        same = started is not None and started.get("key") == key
        argv = list(st.argv)
        if st.resume_dir is not None:  # continue a killed training run, or start one
            argv.append(
                "--resume"
                if same and (run_dir / st.resume_dir / "checkpoints" / "last").exists()
                else "--overwrite"
            )
        elif st.resumable:  # a partial run is continued only when it computes the same thing
            argv.append("--resume" if same else "--overwrite")
        write_json(_marker(run_dir, st.name, ".started"), {"key": key})
        logf = open(run_dir / "logs" / f"{st.name}.log", "w")  # noqa: SIM115 (closed when the stage ends)
        logf.write(f"$ gevrm {shlex.join(argv)}\n")
        logf.flush()
        threads = str(max(1, st.cpus))
        proc = spawn_child(
            [*self.prefix, *argv],
            cwd=run_dir,
            stdout=logf,
            stderr=logf,  # the demo shows one line per running stage; the stage's own output is its log
            env={**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, **(self.env or {})},
        )
        self.running[st.name] = _Running(st, proc, logf, time.perf_counter(), key, parts, reason)
        if self.on_stage:
            self.on_stage(st, "start", 0.0)

    def reap(self, stop: _StopSignals) -> None:
        """Record the stages that exited; a failure stops the others and raises StageFailedError."""
        for name, r in list(self.running.items()):
            code = r.proc.poll()
            if code is None:
                continue
            del self.running[name]
            r.logf.close()
            dt = time.perf_counter() - r.t0
            log_path = Path(r.logf.name)
            if code != 0 and stop.signum is not None:
                self.running[name] = r  # reported by stop_all with the others
                continue
            if code != 0:
                tail = " | ".join(log_path.read_text().strip().splitlines()[-3:])
                self.result.stages.append(
                    StageResult(name, command_line(r.stage), dt, "failed", str(log_path), code)
                )
                self.stop_all(signal.SIGTERM)
                raise StageFailedError(name, log_path, code, tail)
            self.record_done(r, dt, log_path)

    def record_done(self, r: _Running, dt: float, log_path: Path) -> None:
        name = r.stage.name
        rec = {
            "command": command_line(r.stage),
            "seconds": dt,
            "outputs": r.stage.outputs,
            "key": r.key,
            "parts": r.parts,
            "outputs_digest": outputs_digest(self.run_dir, r.stage.outputs),
        }
        write_json(_marker(self.run_dir, name), rec)
        self.finished[name] = rec
        self.result.stages.append(StageResult(name, rec["command"], dt, "done", str(log_path), 0, r.reason))
        if self.on_stage:
            self.on_stage(r.stage, "done", dt)

    def stop_all(self, signum: int) -> None:
        from gevrm_cli.children import stop_group

        sig = signal.SIGINT if signum == signal.SIGINT else signal.SIGTERM
        for r in self.running.values():
            stop_group(r.proc, sig, grace_s=_StopSignals.STAGE_GRACE_S)
            r.logf.close()
            self.result.stages.append(
                StageResult(r.stage.name, command_line(r.stage), time.perf_counter() - r.t0, "interrupted",
                            r.logf.name, r.proc.returncode or -1)
            )  # fmt: skip
        self.running.clear()

    def kill_running(self) -> None:
        from gevrm_cli.children import stop_group

        for r in self.running.values():
            stop_group(r.proc, signal.SIGTERM, grace_s=2.0)


class _StopSignals:
    """SIGTERM/SIGHUP/SIGINT to the demo: remembered here, then passed on to the running stages."""

    STAGE_GRACE_S = 10.0

    def __init__(self) -> None:
        self.signum: int | None = None

    def handle(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum = signum

    def raise_if_stopped(self, run_dir: Path, when: str) -> None:
        if self.signum is not None:
            raise StageInterruptedError(run_dir, when, self.signum)


@contextlib.contextmanager
def _stop_signals() -> Iterator[_StopSignals]:
    stop = _StopSignals()
    if threading.current_thread() is not threading.main_thread():  # handlers live in the main thread
        yield stop
        return
    sigs = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)
    before = {s: signal.signal(s, stop.handle) for s in sigs}
    try:
        yield stop
    finally:
        for s, h in before.items():
            signal.signal(s, h)
