"""Progress reporting as a callback, so library loops never create bars themselves.

Stages accept ``progress: Progress | None``; the CLI passes a rich-backed one (stderr), tests
pass nothing. Fields (``loss=0.12``) show up beside the bar.
"""

from __future__ import annotations

import time
from typing import Any, Protocol


class Progress(Protocol):
    def start(self, total: int | None, description: str = "") -> None: ...

    def advance(self, n: int = 1, **fields: Any) -> None: ...

    def log(self, message: str) -> None: ...


class NullProgress:
    """Does nothing; counts, so callers can still read how far it got."""

    def __init__(self) -> None:
        self.done = 0
        self.total: int | None = None
        self.t0 = time.perf_counter()

    def start(self, total: int | None, description: str = "") -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()

    def advance(self, n: int = 1, **fields: Any) -> None:
        self.done += n

    def log(self, message: str) -> None:
        pass


def ensure(progress: Progress | None) -> Progress:
    return progress if progress is not None else NullProgress()
