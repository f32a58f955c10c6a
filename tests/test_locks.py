"""One writer per output: a second writer is refused in one line and touches nothing; the lock
goes with a killed process; torchrun ranks > 0 never lock."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.locks import OutputInUseError, lock_path, output_lock, read_holder
from tests.data.ingest_helpers import h5_contents

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}

HOLDER = """
import sys
from contextlib import ExitStack
from gevrm_cli.locks import output_lock
with ExitStack() as stack:
    for p in sys.argv[1:]:
        stack.enter_context(output_lock(p))
    print("held", flush=True)
    sys.stdin.read()  # until the test closes our stdin (or kills us)
"""


def refusal(path: Path | str, pid: int) -> re.Pattern[str]:
    return re.compile(
        rf"error: {re.escape(str(path))}: in use by another gevrm process \(pid {pid}, started "
        r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d \w+\); wait for it or stop it"
    )


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (lock files aside) with its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.endswith(".lock")
    }


def start_holder(paths: list[Path], env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, *map(str, paths)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env or ENV,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie waiting for its reaper has finished too
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True


# --------------------------------------------------------------------------- the lock itself


def test_lock_file_beside_output_removed_on_release_and_reentrant(tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "policy"
    assert lock_path(run_dir) == run_dir.resolve().with_name("policy.lock")
    assert lock_path(tmp_path / "x.h5") == (tmp_path / "x.h5").resolve().with_name("x.h5.lock")
    with output_lock(run_dir) as lp:
        assert lp == lock_path(run_dir) and lp.exists() and not run_dir.exists()  # beside, not inside
        rec = json.loads(lp.read_text())
        assert rec["pid"] == os.getpid() and rec["started"]
        with output_lock(str(run_dir)):  # the same process may nest (one command calling another)
            assert lp.exists()
        assert lp.exists()
    assert not lp.exists()


def test_stale_lock_file_of_a_dead_process_is_taken_over(tmp_path: Path) -> None:
    out = tmp_path / "goals.h5"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    lock_path(out).write_text(json.dumps({"pid": int(dead.stdout), "started": "long ago"}) + "\n")
    with output_lock(out) as lp:
        assert json.loads(lp.read_text())["pid"] == os.getpid()


def test_refused_while_held_by_another_process_then_free_after_kill9(tmp_path: Path) -> None:
    out = tmp_path / "run"
    holder = start_holder([out])
    try:
        with pytest.raises(OutputInUseError) as e, output_lock(out):
            pass
        assert refusal(out, holder.pid).fullmatch(f"error: {e.value}")
    finally:
        holder.kill()  # SIGKILL: no cleanup runs, the kernel drops the lock
        holder.wait()
    assert lock_path(out).exists()  # a leftover text file, not a lock
    with output_lock(out) as lp:
        assert read_holder(lp)["pid"] == os.getpid()


def test_torchrun_rank_above_zero_does_not_lock(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "eval"
    job = {"WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29611", "TORCHELASTIC_RUN_ID": "a"}
    for k, v in {**job, "RANK": "1"}.items():
        monkeypatch.setenv(k, v)
    with output_lock(out) as lp:  # nobody holds it: rank 1 goes ahead without a lock file
        assert lp is None and not lock_path(out).exists()
    # its own rank 0 holds it (same job): rank 1 goes ahead
    rank0 = start_holder([out], env={**ENV, **job, "RANK": "0"})
    try:
        assert read_holder(lock_path(out))["pid"] == rank0.pid
        with output_lock(out) as lp:
            assert lp is None
    finally:
        rank0.kill()
        rank0.wait()
    # a live process of another job holds it: rank 1 refuses before writing its shard
    other = start_holder([out])
    try:
        with pytest.raises(OutputInUseError, match="in use by another gevrm process"), output_lock(out):
            pass
    finally:
        other.kill()
        other.wait()


# --------------------------------------------------------------------------- every writing command


@pytest.fixture(scope="module")
def held(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, subprocess.Popen[str]]]:
    """A folder of earlier outputs, every one of them held by another process."""
    root = tmp_path_factory.mktemp("held")
    files = ["x.h5", "latents.h5", "gen.h5", "metrics.json", "emb.npz"]
    dirs = ["collect", "vae", "planner", "policy", "eval", "demo"]
    for f in files:
        (root / f).write_bytes(b"earlier result " + f.encode())
    for d in dirs:
        (root / d).mkdir()
        (root / d / "kept.txt").write_text(f"earlier {d}")
    proc = start_holder([root / p for p in files + dirs])
    yield root, proc
    proc.kill()
    proc.wait()


COMMANDS = {
    "ingest calvin": ["ingest", "calvin", "{src}", "--out", "{r}/x.h5", "--overwrite"],
    "ingest bridge": ["ingest", "bridge", "{src}", "--out", "{r}/x.h5", "--overwrite"],
    "ingest teleop": ["ingest", "teleop", "{src}", "--out", "{r}/x.h5", "--resume"],
    "ingest lerobot": ["ingest", "lerobot", "{src}", "--out", "{r}/x.h5", "--overwrite"],
    "collect": ["collect", "--scenes", "A", "--episodes", "1", "--out", "{r}/collect", "--overwrite"],
    "train vae": ["train", "vae", "--data", "{h5}", "--out", "{r}/vae", "--steps", "1", "--overwrite"],
    "train planner": ["train", "planner", "--data", "{h5}", "--vae", "{r}/vae", "--out", "{r}/planner", "--overwrite"],
    "train policy": ["train", "policy", "--data", "{h5}", "--out", "{r}/policy", "--steps", "1", "--resume"],
    "encode": ["encode", "--vae", "{r}/vae", "--data", "{h5}", "--out", "{r}/latents.h5", "--overwrite"],
    "generate": ["generate", "--planner", "{r}/planner", "--data", "{h5}", "--out", "{r}/gen.h5", "--overwrite"],
    "metrics": ["metrics", "{r}/gen.h5", "--metrics", "ssim", "--out", "{r}/metrics.json"],
    "eval": ["eval", "--policy", "expert", "--chains", "1", "--out", "{r}/eval", "--overwrite"],
    "embed": ["embed", "{r}/policy", "--data", "{h5}", "--out", "{r}/emb.npz"],
    "demo": ["demo", "--quick", "--out", "{r}/demo"],
}  # fmt: skip


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_writing_command_refuses_a_held_output_and_touches_nothing(
    name: str,
    held: tuple[Path, subprocess.Popen[str]],
    calvin_split: Path,
    calvin_h5: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    root, holder = held
    argv = [a.format(r=root, src=calvin_split, h5=calvin_h5) for a in COMMANDS[name]]
    out = Path(argv[argv.index("--out") + 1])
    before = snapshot(root)
    assert run(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and refusal(out, holder.pid).fullmatch(err[0]), err
    assert snapshot(root) == before


# --------------------------------------------------------------------------- a real writer, killed


def _next_item(sidecar: Path) -> int:
    """Work items an ingest has committed so far (its resume point)."""
    try:
        return int(json.loads(sidecar.read_text())["state"]["next_item"])
    except (OSError, ValueError, KeyError):
        return 0


def test_second_ingest_refused_mid_run_then_kill9_and_resume(
    calvin_split: Path, calvin_h5: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d.h5"
    shutil.copy(calvin_h5, out)  # an earlier finished result that the writers replace
    partial, side = out.with_name("d.h5.partial"), out.with_name("d.h5.partial.json")
    argv = ["ingest", "calvin", str(calvin_split), "--out", str(out)]
    # item 0 is committed, then the first ingest sleeps 15 s before item 1 (of 2)
    first = subprocess.Popen(
        [sys.executable, "-m", "gevrm_cli", *argv, "--overwrite"],
        env={**ENV, "GEVRM_TEST_ITEM_DELAY": "15"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        t0 = time.monotonic()
        while not (side.exists() and _next_item(side) >= 1):
            assert first.poll() is None, first.stderr.read().decode() if first.stderr else ""
            assert time.monotonic() - t0 < 120, "the first ingest made no progress"
            time.sleep(0.05)
        assert read_holder(lock_path(out))["pid"] == first.pid
        final, inode = out.read_bytes(), partial.stat().st_ino
        for extra in (["--overwrite"], ["--resume"]):
            assert run([*argv, *extra]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and refusal(out, first.pid).fullmatch(err[0]), err
        # the refused runs neither replaced the earlier result nor restarted the first's work
        assert out.read_bytes() == final and partial.stat().st_ino == inode
    finally:
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
    assert partial.exists() and lock_path(out).exists()  # killed mid-run: its files stay, unlocked
    assert run([*argv, "--resume", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resumed_from_item"] >= 1  # continued the killed run's partial file
    got, want = h5_contents(out), h5_contents(calvin_h5)
    assert got.keys() == want.keys()
    for k in want:
        if k != "attrs":
            assert (got[k] == want[k]).all(), k
    assert not lock_path(out).exists() and not partial.exists()
