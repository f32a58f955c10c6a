"""Worker processes → the writer: decoded blocks through RAM-backed memory, not the pool's pipe.

Pickling decoded frames through the pipe made the writer the bottleneck of a ``--workers`` ingest, so
large arrays go through a file in /dev/shm that the writer maps; only names, shapes and dtypes are
pickled, and an all-zero camera (Bridge RLDS's dummies) travels as its shape alone.

Camera arrays go into slots of a shared-memory arena mapped before the pool forks, reused block
after block, because fresh tmpfs pages per block were most of the transfer's cost. A worker that finds
no free slot, or a block larger than one, falls back to a file, so nothing ever waits for a slot. The
writer, not the workers, compresses (the alternative lost). Figures: bench/README.md §2.4, §2.2.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import logging
import mmap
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

log = logging.getLogger(__name__)

_SPILL_MIN_BYTES = 1 << 20
SLOT_BYTES = 64 << 20  # one block's cameras: CALVIN's 256 frames are 36 MB, a Bridge episode 5-40
ARENA_MAX_BYTES = 1 << 30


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


@dataclass(frozen=True)
class InSlot:
    """A camera array a worker copied into an arena slot."""

    slot: int
    offset: int
    shape: tuple[int, ...]

    def __len__(self) -> int:
        return int(self.shape[0])


class Arena:
    """``slots`` shared-memory buffers of ``slot_bytes``, mapped before the pool forks so every
    worker shares them; a lock-guarded flag per slot says which are taken."""

    def __init__(self, slots: int, slot_bytes: int = SLOT_BYTES, ctx: Any = None) -> None:
        self.slots, self.slot_bytes = slots, slot_bytes
        self.mem = mmap.mmap(-1, slots * slot_bytes)  # anonymous and MAP_SHARED: survives fork
        self.taken = (ctx or mp.get_context("fork")).Array(ctypes.c_int8, slots, lock=True)

    def take(self) -> int | None:
        with self.taken.get_lock():
            for i in range(self.slots):
                if not self.taken[i]:
                    self.taken[i] = 1
                    return i
        return None

    def free(self, slot: int) -> None:
        with self.taken.get_lock():
            self.taken[slot] = 0

    def n_free(self) -> int:
        with self.taken.get_lock():
            return sum(1 for i in range(self.slots) if not self.taken[i])

    def view(self, slot: int, offset: int, shape: tuple[int, ...]) -> np.ndarray:
        n = int(np.prod(shape))
        return np.frombuffer(self.mem, np.uint8, n, slot * self.slot_bytes + offset).reshape(shape)


def _is_frames(v: Any) -> bool:
    return isinstance(v, np.ndarray) and v.dtype == np.uint8 and v.ndim == 4 and v.size > 0


def _to_slot(blk: Block, arena: Arena) -> None:
    """Copy the block's camera arrays (all-zero ones are Zeros by now) into one free slot, if
    they fit and one is free."""
    arrays = [(piece, k, v) for piece in blk.pieces for k, v in piece.cameras.items() if _is_frames(v)]
    sizes = [-(-v.nbytes // 64) * 64 for _, _, v in arrays]  # 64-byte aligned, as c-blosc likes
    if not arrays or sum(sizes) > arena.slot_bytes:
        return
    slot = arena.take()
    if slot is None:
        return
    off = 0
    for (piece, k, v), size in zip(arrays, sizes):
        np.copyto(arena.view(slot, off, v.shape), v)
        piece.cameras[k] = InSlot(slot, off, tuple(v.shape))
        off += size


def _spill_array(v: Any, folder: str) -> Any:
    if isinstance(v, np.ndarray) and v.size and v.nbytes >= max(1, _SPILL_MIN_BYTES):
        path = os.path.join(folder, f"{os.getpid()}-{next(_SPILL_COUNT)}")
        np.ascontiguousarray(v).tofile(path)
        return Spilled(path, tuple(v.shape), v.dtype.str)
    return v


@dataclass
class Held:
    """What a mapped-in block keeps until it is written: its spill files and its arena slots."""

    paths: list[str]
    slots: set[int]
    arena: Arena | None = None

    def release(self) -> None:
        """Unlink the files and free the slots. Whoever still reads a slot (the writer's
        compression threads) must have finished: a worker may overwrite it at once."""
        for p in self.paths:
            os.unlink(p)
        if self.arena is not None:
            for s in self.slots:
                self.arena.free(s)
        self.paths, self.slots = [], set()


def _map(v: Any, held: Held) -> Any:
    if isinstance(v, Zeros):  # a read-only view of one zero frame, no memory per row
        return np.broadcast_to(np.zeros(v.shape[1:], np.uint8), v.shape)
    if isinstance(v, InSlot):
        assert held.arena is not None  # only blocks() hands out InSlot, with its arena
        held.slots.add(v.slot)
        out = held.arena.view(v.slot, v.offset, v.shape)
        out.flags.writeable = False
        return out
    if isinstance(v, Spilled):
        held.paths.append(v.path)
        return np.memmap(v.path, dtype=np.dtype(v.dtype), mode="r", shape=v.shape)
    return v


def spill(blk: Block, folder: str, arena: Arena | None = None) -> Block:
    for piece in blk.pieces:  # all-zero cameras first: each is scanned once, and goes as a shape
        for k, v in piece.cameras.items():
            if _is_frames(v) and all_zero(v):
                piece.cameras[k] = Zeros(tuple(v.shape))
    if arena is not None:
        _to_slot(blk, arena)
    for piece in blk.pieces:
        for d in (piece.frames, piece.cameras):
            for k, v in d.items():
                d[k] = _spill_array(v, folder)
    return blk


def unspill(blk: Block, arena: Arena | None = None) -> Held:
    """Map the spilled arrays of a block back in (read-only, no copy); what it holds until written."""
    held = Held([], set(), arena)
    for piece in blk.pieces:
        for d in (piece.frames, piece.cameras):
            for k, v in d.items():
                d[k] = _map(v, held)
    return held


# ------------------------------------------------------------------ worker side
_WORKER_READ: Callable[[Any], Block] | None = None
_WORKER_SPILL: str | None = None
_WORKER_ARENA: Arena | None = None


def _init_worker(read: Callable[[Any], Block], folder: str | None = None, arena: Arena | None = None) -> None:
    global _WORKER_READ, _WORKER_SPILL, _WORKER_ARENA
    _WORKER_READ, _WORKER_SPILL, _WORKER_ARENA = read, folder, arena


def _call(item: Any) -> Block | BaseException:
    assert _WORKER_READ is not None  # set by _init_worker (internal invariant)
    try:
        blk = _WORKER_READ(item)
        return spill(blk, _WORKER_SPILL, _WORKER_ARENA) if _WORKER_SPILL else blk
    except BaseException as e:  # shipped back and re-raised in the writer, in order
        return e


# ------------------------------------------------------------------ writer side
def blocks(
    items: Sequence[Any],
    read: Callable[[Any], Block],
    workers: int,
    folder: Path | None = None,
    slot_bytes: int = SLOT_BYTES,
) -> Iterator[tuple[Block | BaseException, Held]]:
    """Blocks of ``items`` in order, mapped in, each with what it holds: read here (``workers``
    0) or in worker processes. Release a block's ``Held`` once it is written."""
    if workers <= 0 or len(items) <= 1:
        for it in items:
            try:
                yield read(it), Held([], set())
            except DatasetFormatError as e:
                yield e, Held([], set())
        return
    fork = os.name == "posix"
    ctx = mp.get_context("fork" if fork else "spawn")
    arena = None
    if fork and folder is not None and slot_bytes:
        # Two slots per worker and two for the writer's side (the block being written and the
        # next), at most ARENA_MAX_BYTES: pages are touched only as blocks use them.
        slots = max(2, min(2 * workers + 2, ARENA_MAX_BYTES // slot_bytes))
        try:
            arena = Arena(slots, slot_bytes, ctx)
        except OSError as e:  # no room for the mapping: every block goes through files
            log.info("ingest: no shared-memory arena (%s); workers hand blocks over in files", e)
    initargs = (read, str(folder) if folder else None, arena)
    with ctx.Pool(workers, initializer=_init_worker, initargs=initargs) as pool:
        # imap keeps order; chunksize 1 hands items out one at a time.
        for blk in pool.imap(_call, items, chunksize=1):
            yield blk, unspill(blk, arena) if isinstance(blk, Block) else Held([], set())
