"""Worker processes → the writer: decoded blocks through RAM-backed files.

Pickling decoded frames through the pool's pipe cost the writer ~10 ms of CPU per MiB (measured:
472 MiB of frames took 3.4-6 s of writer CPU and 40-160 s wall on the shared 2-core machine,
against 0.2 s and 3 s through files): with 2 workers the writer became the bottleneck and ingest
ran at half the speed of 1 process. Large arrays now go through a file in /dev/shm that the
writer maps; only names, shapes and dtypes are pickled, and an all-zero camera (Bridge RLDS's
dummies) travels as its shape alone.

Tried and measured against this (bench/README.md): compressing the camera chunks in the workers
as a second pool task once a block's first row is known, so the writer only copies bytes. The
extra pass through /dev/shm cost more than the writer saved (600-frame RLDS, 2 workers, median
of 6 interleaved runs: 2.00 s against 1.72 s), so the writer compresses.
"""

from __future__ import annotations

import hashlib
import itertools
import multiprocessing as mp
import os
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data.ingest.blocks import Block
from gevrm_cli.data.stats import all_zero
from gevrm_cli.errors import DatasetFormatError

_SPILL_MIN_BYTES = 1 << 20


@dataclass(frozen=True)
class Spilled:
    """An array a worker wrote to a file in the spill folder."""

    path: str
    shape: tuple[int, ...]
    dtype: str

    def __len__(self) -> int:
        return int(self.shape[0])


def spill_dir(out: Path) -> Path:
    """A per-output folder for worker → writer transfers, in /dev/shm when there is one. Named
    after the output so a resumed ingest clears what a killed one left behind."""
    base = Path("/dev/shm") if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    tag = hashlib.sha256(str(Path(out).resolve()).encode()).hexdigest()[:12]
    return Path(base or tempfile.gettempdir()) / f"gevrm-ingest-{tag}"


_SPILL_COUNT = itertools.count()


@dataclass(frozen=True)
class Zeros:
    """An all-zero camera array (Bridge RLDS's dummy cameras), sent as its shape alone."""

    shape: tuple[int, ...]

    def __len__(self) -> int:
        return int(self.shape[0])


def _spill_camera(v: Any, folder: str) -> Any:
    if isinstance(v, np.ndarray) and v.dtype == np.uint8 and v.ndim == 4 and v.size and all_zero(v):
        return Zeros(tuple(v.shape))
    return _spill_array(v, folder)


def _spill_array(v: Any, folder: str) -> Any:
    if isinstance(v, np.ndarray) and v.nbytes >= max(1, _SPILL_MIN_BYTES):
        path = os.path.join(folder, f"{os.getpid()}-{next(_SPILL_COUNT)}")
        np.ascontiguousarray(v).tofile(path)
        return Spilled(path, tuple(v.shape), v.dtype.str)
    return v


def _map(v: Any, paths: list[str]) -> Any:
    if isinstance(v, Zeros):  # a read-only view of one zero frame, no memory per row
        return np.broadcast_to(np.zeros(v.shape[1:], np.uint8), v.shape)
    if isinstance(v, Spilled):
        paths.append(v.path)
        return np.memmap(v.path, dtype=np.dtype(v.dtype), mode="r", shape=v.shape)
    return v


def spill(blk: Block, folder: str) -> Block:
    for piece in blk.pieces:
        for k, v in piece.frames.items():
            piece.frames[k] = _spill_array(v, folder)
        for k, v in piece.cameras.items():
            piece.cameras[k] = _spill_camera(v, folder)
    return blk


def unspill(blk: Block) -> list[str]:
    """Map the spilled arrays of a block back in (read-only, no copy); returns their paths."""
    paths: list[str] = []
    for piece in blk.pieces:
        for d in (piece.frames, piece.cameras):
            for k, v in d.items():
                d[k] = _map(v, paths)
    return paths


# ------------------------------------------------------------------ worker side
_WORKER_READ: Callable[[Any], Block] | None = None
_WORKER_SPILL: str | None = None


def _init_worker(read: Callable[[Any], Block], folder: str | None = None) -> None:
    global _WORKER_READ, _WORKER_SPILL
    _WORKER_READ, _WORKER_SPILL = read, folder


def _call(item: Any) -> Block | BaseException:
    assert _WORKER_READ is not None  # set by _init_worker (internal invariant)
    try:
        blk = _WORKER_READ(item)
        return spill(blk, _WORKER_SPILL) if _WORKER_SPILL else blk
    except BaseException as e:  # shipped back and re-raised in the writer, in order
        return e


# ------------------------------------------------------------------ writer side
def blocks(
    items: Sequence[Any], read: Callable[[Any], Block], workers: int, folder: Path | None = None
) -> Iterator[Block | BaseException]:
    """Blocks of ``items`` in order: read here (``workers`` 0) or in worker processes."""
    if workers <= 0 or len(items) <= 1:
        for it in items:
            try:
                yield read(it)
            except DatasetFormatError as e:
                yield e
        return
    ctx = mp.get_context("fork" if os.name == "posix" else "spawn")
    with ctx.Pool(
        workers, initializer=_init_worker, initargs=(read, str(folder) if folder else None)
    ) as pool:
        # imap keeps order; chunksize 1 hands items out one at a time.
        yield from pool.imap(_call, items, chunksize=1)
