"""Child processes that die with their parent (the stages of `gevrm demo`).

Parent side: :func:`spawn_child` starts a command in its own process group with a parent-death
signal (Linux ``prctl(PR_SET_PDEATHSIG)``), so a ``kill -9`` of the parent still ends it, and
:func:`stop_group` ends the child and everything it started (worker pools) when the parent is
told to stop.

Child side: :func:`arm_child` (called by ``gevrm`` at start-up when ``GEVRM_PARENT_PID`` is set)
makes SIGTERM/SIGHUP end the child's whole process group, and, where no parent-death signal could
be armed (not Linux, or prctl refused), starts a thread that polls ``os.getppid()`` instead.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import IO, Any

PARENT_ENV = "GEVRM_PARENT_PID"
PR_SET_PDEATHSIG = 1
PR_GET_PDEATHSIG = 2


@functools.cache
def _libc() -> Any | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)  # the C library the interpreter already uses
    except OSError:
        return None


def set_parent_death_signal(sig: int = signal.SIGTERM, libc: Any | None = None) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies; False if unsupported."""
    libc = libc or _libc()
    if libc is None:
        return False
    try:
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (AttributeError, OSError):
        return False


def parent_death_signal() -> int:
    """The armed parent-death signal, 0 when none (or the platform has none)."""
    libc = _libc()
    if libc is None:
        return 0
    out = ctypes.c_int(0)
    try:
        if libc.prctl(PR_GET_PDEATHSIG, ctypes.byref(out), 0, 0, 0) != 0:
            return 0
    except (AttributeError, OSError):
        return 0
    return out.value


def _die_with(parent: int) -> Callable[[], None]:
    libc = _libc()  # loaded here: the child between fork and exec must not import or load

    def preexec() -> None:
        set_parent_death_signal(signal.SIGTERM, libc)
        if os.getppid() != parent:  # the parent died before the signal was armed
            os._exit(1)

    return preexec


def spawn_child(
    argv: Sequence[str],
    *,
    cwd: str | os.PathLike[str] | None = None,
    env: dict[str, str] | None = None,
    stdout: IO[Any] | int | None = None,
    stderr: IO[Any] | int | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``argv`` as the leader of a new process group that dies with this process.

    The parent-death signal fires when the *thread* that forked exits, so call this from the
    thread that waits for the child.
    """
    me = os.getpid()
    return subprocess.Popen(
        list(argv),
        cwd=cwd,
        env={**(os.environ if env is None else env), PARENT_ENV: str(me)},
        stdout=stdout,
        stderr=stderr,
        process_group=0,  # its own group: Ctrl-C reaches it only through us, and we can end its workers
        preexec_fn=_die_with(me),
    )


def stop_group(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, grace_s: float = 10.0) -> int:
    """Send ``sig`` to the child's process group; SIGKILL the group if it is not gone in ``grace_s``."""
    deadline = time.monotonic() + grace_s
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)
    try:
        code = proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        code = None
    # The leader may be gone while its workers linger: the group lives until its last member does.
    while code is not None and time.monotonic() < deadline and _group_alive(proc.pid):
        time.sleep(0.05)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    return proc.wait() if code is None else code


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def _end_group(signum: int, _frame: object = None) -> None:
    """SIGTERM/SIGHUP in an armed child: end its process group (itself included) with the signal."""
    signal.signal(signum, signal.SIG_DFL)
    if os.getpgrp() == os.getpid():  # only a group leader we started may speak for the group
        os.killpg(os.getpgrp(), signum)
    os.kill(os.getpid(), signum)


def watch_parent(parent: int, interval_s: float = 0.5) -> threading.Thread:
    """A daemon thread that ends this process (and its group) once ``parent`` is no longer its parent."""

    def run() -> None:
        while os.getppid() == parent:
            time.sleep(interval_s)
        if os.getpgrp() == os.getpid():
            with contextlib.suppress(OSError):
                os.killpg(os.getpgrp(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(interval_s * 4)
        os._exit(143)  # SIGTERM was caught and ignored somewhere: leave anyway

    t = threading.Thread(target=run, name="gevrm-parent-watch", daemon=True)
    t.start()
    return t


def arm_child() -> bool:
    """In a process started by :func:`spawn_child`: die with the parent, taking our workers along.

    Returns False (and does nothing) when this process was not started that way.
    """
    raw = os.environ.pop(PARENT_ENV, None)  # our own children are not stages
    if not raw:
        return False
    try:
        parent = int(raw)
    except ValueError:
        return False
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, _end_group)
    if parent_death_signal() == 0:
        watch_parent(parent)
    elif os.getppid() != parent:
        _end_group(signal.SIGTERM)
    return True
