"""`gevrm demo`: the whole GEVRM pipeline on the embedded benchmark, as the commands a user runs.

Each stage is one `gevrm` command run in a child process (exactly what the report lists), with
its stdout in ``RUN/logs/<stage>.log`` and its progress bars on the terminal. A stage that
finished is recorded in ``RUN/stages/<stage>.json`` and skipped when the demo is run again or
resumed after a kill; its outputs are checked before skipping.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gevrm_cli.errors import GevrmError
from gevrm_cli.utils import write_json

log = logging.getLogger(__name__)


@dataclass
class Stage:
    name: str
    argv: list[str]
    """Arguments after `gevrm` (paths relative to the run folder are made absolute by the caller)."""
    outputs: list[str]
    """Paths (relative to the run folder) that must exist for the stage to count as done."""
    description: str = ""


@dataclass
class StageResult:
    name: str
    command: str
    seconds: float
    status: str  # "done" | "reused" | "failed"
    log: str
    returncode: int = 0


@dataclass
class DemoResult:
    run_dir: Path
    stages: list[StageResult] = field(default_factory=list)
    seconds: float = 0.0


class StageFailedError(GevrmError):
    def __init__(self, stage: str, log_path: Path, code: int, tail: str) -> None:
        super().__init__(f"{log_path}: demo stage {stage!r} failed (exit {code}); last lines: {tail}")


def command_line(stage: Stage) -> str:
    return "gevrm " + shlex.join(stage.argv)


def _done(run_dir: Path, stage: Stage) -> dict[str, Any] | None:
    marker = run_dir / "stages" / f"{stage.name}.json"
    if not marker.exists():
        return None
    rec = json.loads(marker.read_text())
    if rec.get("command") != command_line(stage):
        return None  # options changed: redo
    if not all((run_dir / o).exists() for o in stage.outputs):
        return None
    return rec


def run_stages(
    run_dir: Path,
    stages: list[Stage],
    on_stage: Callable[[Stage, str, float], None] | None = None,
    env: dict[str, str] | None = None,
) -> DemoResult:
    """Run (or reuse) each stage in order; stop at the first failure with its log tail."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "stages").mkdir(exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    result = DemoResult(run_dir)
    t_all = time.perf_counter()
    for st in stages:
        log_path = run_dir / "logs" / f"{st.name}.log"
        cmd = command_line(st)
        rec = _done(run_dir, st)
        if rec is not None:
            result.stages.append(StageResult(st.name, cmd, float(rec["seconds"]), "reused", str(log_path)))
            if on_stage:
                on_stage(st, "reused", float(rec["seconds"]))
            continue
        if on_stage:
            on_stage(st, "start", 0.0)
        t0 = time.perf_counter()
        with open(log_path, "w") as logf:
            logf.write(f"$ {cmd}\n")
            logf.flush()
            proc = subprocess.run(
                [sys.executable, "-m", "gevrm_cli", *st.argv],
                cwd=run_dir,
                stdout=logf,
                stderr=None,  # progress bars stay on the terminal
                env={**os.environ, **(env or {})},
                check=False,
            )
        dt = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = " | ".join(log_path.read_text().strip().splitlines()[-3:])
            result.stages.append(StageResult(st.name, cmd, dt, "failed", str(log_path), proc.returncode))
            raise StageFailedError(st.name, log_path, proc.returncode, tail)
        write_json(
            run_dir / "stages" / f"{st.name}.json", {"command": cmd, "seconds": dt, "outputs": st.outputs}
        )
        result.stages.append(StageResult(st.name, cmd, dt, "done", str(log_path)))
        if on_stage:
            on_stage(st, "done", dt)
    result.seconds = time.perf_counter() - t_all
    return result
