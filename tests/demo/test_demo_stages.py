"""Demo stages die with the demo: SIGTERM/SIGINT stop the running stage and its workers with one
line; a kill -9 of the demo still ends them (parent-death signal, or the parent watcher)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}

# A stage that arms itself like `gevrm` does, starts a worker, records both pids, then sleeps.
STAGE = """
import subprocess, sys, time
from pathlib import Path
from gevrm_cli.children import arm_child
arm_child()
worker = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
Path(sys.argv[1]).write_text(f"{__import__('os').getpid()} {worker.pid}")
time.sleep(120)
"""

# `gevrm demo`'s stage runner on one such stage; a GevrmError ends it the way the CLI does.
DEMO = """
import sys
from pathlib import Path
from gevrm_cli.demo import Stage, run_stages
from gevrm_cli.errors import GevrmError
run_dir, pids = Path(sys.argv[1]), sys.argv[2]
try:
    run_stages(run_dir, [Stage("sleep", [pids], ["never"])], launcher=[sys.executable, "-c", sys.argv[3]])
except GevrmError as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(e.exit_code)
"""


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie waiting for its reaper has finished too
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True


def wait_for(cond, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, what
        time.sleep(0.05)


def start_demo(tmp_path: Path) -> tuple[subprocess.Popen[str], list[int]]:
    pids = tmp_path / "pids"
    demo = subprocess.Popen(
        [sys.executable, "-c", DEMO, str(tmp_path / "run"), str(pids), STAGE],
        env=ENV,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for(lambda: pids.exists() and len(pids.read_text().split()) == 2, 120, "the stage never started")
    return demo, [int(p) for p in pids.read_text().split()]


def reap(pids: list[int]) -> None:
    for pid in pids:
        if not gone(pid):
            os.kill(pid, signal.SIGKILL)


def test_kill9_of_the_demo_ends_its_stage_and_the_stage_workers(tmp_path: Path) -> None:
    demo, (stage, worker) = start_demo(tmp_path)
    try:
        demo.kill()  # SIGKILL: the demo runs no code at all
        demo.wait()
        wait_for(lambda: gone(stage) and gone(worker), 10, "the stage outlived the demo")
    finally:
        reap([stage, worker])
    assert not (tmp_path / "run" / "stages" / "sleep.json").exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_stop_signal_to_the_demo_stops_the_stage_with_one_line(tmp_path: Path, sig: signal.Signals) -> None:
    demo, (stage, worker) = start_demo(tmp_path)
    try:
        demo.send_signal(sig)
        _, err = demo.communicate(timeout=30)
        assert demo.returncode == 128 + sig
        lines = err.strip().splitlines()
        assert lines[-1] == (
            f"error: {tmp_path / 'run'}: demo interrupted by {sig.name} during stage 'sleep' "
            "(stage stopped); rerun the same command to resume"
        ), err
        wait_for(lambda: gone(stage) and gone(worker), 10, "the stage outlived the demo")
    finally:
        demo.kill()
        reap([stage, worker])
    assert not (tmp_path / "run" / "stages" / "sleep.json").exists()


def test_watcher_ends_a_child_without_parent_death_signal(tmp_path: Path) -> None:
    """Where prctl is unavailable the child polls its parent: started here without the signal."""
    pids = tmp_path / "pids"
    parent_code = (
        "import os, subprocess, sys, time\n"
        "env = {**os.environ, 'GEVRM_PARENT_PID': str(os.getpid())}\n"
        "subprocess.Popen([sys.executable, '-c', sys.argv[1], sys.argv[2]], env=env, process_group=0)\n"
        "time.sleep(120)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code, STAGE, str(pids)], env=ENV)
    try:
        wait_for(lambda: pids.exists() and len(pids.read_text().split()) == 2, 120, "the child never started")
        child, worker = (int(p) for p in pids.read_text().split())
        parent.kill()
        parent.wait()
        wait_for(lambda: gone(child) and gone(worker), 10, "the watcher did not end the orphan")
    finally:
        parent.kill()
        if pids.exists():
            reap([int(p) for p in pids.read_text().split()])


def test_parent_death_signal_is_armed_in_a_spawned_child() -> None:
    from gevrm_cli.children import spawn_child

    code = "from gevrm_cli.children import parent_death_signal; print(parent_death_signal())"
    proc = spawn_child([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE)
    out, _ = proc.communicate(timeout=60)
    assert int(out) == signal.SIGTERM
