"""One writer per output: an advisory ``fcntl.flock`` lock file beside each output file or folder.

Every command that writes an output (``ingest``, ``collect``, ``train *``, ``encode``,
``generate``, ``metrics``, ``eval``, ``embed``, ``demo``) holds ``<out>.lock`` for its lifetime::

    with output_lock(out_dir):
        ...  # delete (``--overwrite``), resume and write under out_dir

The lock file sits *beside* the output (``runs/policy`` → ``runs/policy.lock``, ``x.h5`` →
``x.h5.lock``), never inside it, so ``--overwrite`` cannot delete a held lock and the folder's
contents stay what the resume logic expects. It records the holder's pid, host, start time and
command line. The kernel drops the lock when the holding process dies however it dies (kill -9
included), so a crash never leaves a stale lock: a leftover file is just text and the next writer
takes it over. A clean exit removes the file.

A second writer gets :class:`OutputInUseError` (one line, exit 2) before it touches anything.
Under torchrun only rank 0 takes the lock; the other ranks write only their own shard files, and
they refuse too when a live process of a *different* job holds the output.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from gevrm_cli.errors import ConfigError, GevrmError

LOCK_SUFFIX = ".lock"


class OutputInUseError(GevrmError):
    """Another live gevrm process holds the output's lock."""

    def __init__(self, path: str | Path, holder: dict[str, Any]) -> None:
        self.path, self.holder = str(path), holder
        pid = holder.get("pid", "unknown")
        host = holder.get("host")
        where = f"pid {pid}" if not host or host == socket.gethostname() else f"pid {pid} on {host}"
        super().__init__(
            f"{self.path}: in use by another gevrm process ({where}, started "
            f"{holder.get('started', 'unknown')}); wait for it or stop it"
        )


def lock_path(out: str | Path) -> Path:
    """``<out>.lock`` beside the output (symlinks resolved, so two spellings share one lock)."""
    p = Path(out).expanduser().resolve()
    if not p.name:
        raise ConfigError("--out", str(out), "cannot be the filesystem root")
    return p.with_name(p.name + LOCK_SUFFIX)


def _rank() -> int:
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0


def _job_key() -> str | None:
    """What the ranks of one torchrun job share (and a concurrent job cannot: the store's port)."""
    if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
        return None
    parts = [os.environ.get(k, "") for k in ("MASTER_ADDR", "MASTER_PORT", "TORCHELASTIC_RUN_ID")]
    return "/".join(parts)


def _holder_record() -> dict[str, Any]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": "gevrm " + " ".join(sys.argv[1:]),
        "job": _job_key(),
    }


def read_holder(path: str | Path, wait_s: float = 1.0) -> dict[str, Any]:
    """The record in a lock file ({} if unreadable). Waits briefly: a new holder writes it just
    after taking the lock."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            text = Path(path).read_text()
            if text.strip():
                rec = json.loads(text)
                return rec if isinstance(rec, dict) else {}
        except (OSError, ValueError):
            pass
        if time.monotonic() >= deadline:
            return {}
        time.sleep(0.02)


def _pid_alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# Locks this process holds: path -> [fd, depth]. flock conflicts between two descriptors of one
# process too, so a nested output_lock on the same path (a command calling another) re-enters.
_held: dict[str, list[int]] = {}
_held_guard = threading.Lock()


def _acquire(lp: Path, shown: str | Path) -> int:
    lp.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise GevrmError(f"{lp}: cannot create the lock file ({e.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise GevrmError(f"{lp}: cannot lock ({e.strerror})") from None
            raise OutputInUseError(shown, read_holder(lp)) from None
        # The previous holder unlinks the file on release: if we locked an unlinked inode, a third
        # process may hold a fresh file at the same path, so start over on the current one.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lp))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    data = (json.dumps(_holder_record()) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)
    return fd


def _check_foreign(lp: Path, shown: str | Path) -> None:
    """A rank > 0 never locks (its rank 0 does), but it still refuses an output that a live
    process of another job holds, before writing its own shard."""
    if not lp.exists():
        return
    rec = read_holder(lp, wait_s=0.0)
    if not rec or rec.get("job") == _job_key() or rec.get("host") != socket.gethostname():
        return
    if _pid_alive(rec.get("pid")):
        raise OutputInUseError(shown, rec)


@contextlib.contextmanager
def output_lock(out: str | Path) -> Iterator[Path | None]:
    """Hold ``<out>.lock`` exclusively while the block runs; yield the lock file's path.

    Raises :class:`OutputInUseError` at once (no waiting) when another live process holds it.
    Under torchrun (``RANK`` > 0) yields None without locking: rank 0 holds the lock for the job.
    """
    lp = lock_path(out)
    if _rank() != 0:
        _check_foreign(lp, out)
        yield None
        return
    key = str(lp)
    with _held_guard:
        entry = _held.get(key)
        if entry is not None:
            entry[1] += 1
        else:
            _held[key] = [_acquire(lp, out), 1]
    try:
        yield lp
    finally:
        with _held_guard:
            entry = _held[key]
            entry[1] -= 1
            if entry[1] == 0:
                del _held[key]
                # Unlink while still holding the lock, then close (which releases it).
                with contextlib.suppress(OSError):
                    if os.path.samestat(os.fstat(entry[0]), os.stat(lp)):
                        lp.unlink()
                os.close(entry[0])
