"""The CLI's one rich Console (stderr for logs and progress; results go to stdout)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.progress import Progress as RichProgress
from rich.table import Table

err = Console(stderr=True)
out = Console()


class RichReporter:
    """Adapter from the library's Progress protocol to a rich progress bar."""

    def __init__(self, bar: RichProgress, unit: str) -> None:
        self.bar, self.unit = bar, unit
        self.task: Any = None
        self.t0 = time.perf_counter()
        self.done = 0

    def start(self, total: int | None, description: str = "") -> None:
        if self.task is not None:
            self.bar.remove_task(self.task)
        self.t0, self.done = time.perf_counter(), 0
        self.task = self.bar.add_task(description or "working", total=total, info="")

    def advance(self, n: int = 1, **fields: Any) -> None:
        if self.task is None:
            self.start(None)
        self.done += n
        rate = self.done / max(time.perf_counter() - self.t0, 1e-9)
        parts = [f"{rate:,.1f} {self.unit}/s"]
        parts += [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items()]
        self.bar.update(self.task, advance=n, info=" ".join(parts))

    def log(self, message: str) -> None:
        self.bar.console.print(message)


@contextlib.contextmanager
def progress(unit: str = "it", enabled: bool = True) -> Iterator[RichReporter]:
    """A rich progress bar on stderr; disabled (still counting) for --json/--quiet runs."""
    bar = RichProgress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=err,
        disable=not enabled,
        transient=False,
    )
    with bar:
        yield RichReporter(bar, unit)


@contextlib.contextmanager
def c_stdout_to_stderr() -> Iterator[None]:
    """pybullet prints from C straight to fd 1; keep stdout clean for tables and --json."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def kv_table(title: str, rows: dict[str, Any]) -> Table:
    t = Table(title=title, show_header=False, title_justify="left")
    t.add_column("key", style="bold")
    t.add_column("value")
    for k, v in rows.items():
        t.add_row(str(k), f"{v:.4g}" if isinstance(v, float) else str(v))
    return t


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"
