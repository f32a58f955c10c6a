"""``SharedDataLoader``: a torch DataLoader whose workers hand batches over through reused
shared-memory slots instead of a fresh shared-memory file per batch.

    loader = SharedDataLoader(WindowDataset("calvin_d.h5", window=16), batch_size=8, num_workers=2)
    for batch in loader:   # the same batches as DataLoader(...) would give, tensors and all
        ...

Why: torch's workers collate every batch into a new shared-memory segment that the kernel must
allocate and zero page by page, and the main process maps it afresh; that transfer, not reading the
data, bounded every loader (bench/README.md §2.8, §2.1). Here each worker owns a few slots of one
anonymous shared mapping made before the workers fork; it stacks the batch straight into a free slot
and sends only offsets, shapes and dtypes; the main process builds the tensors as views of the slot.
A slot is free again when every tensor (and view) built from it has been garbage-collected, so a
batch stays valid for as long as it is referenced, as with DataLoader.

Nothing ever waits for a slot: a worker that finds all of its slots still referenced (the
consumer keeps batches around), or a batch larger than a slot, collates the usual way for that
batch. Without workers, or where workers do not fork, this is a plain DataLoader.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import itertools
import logging
import math
import mmap
import multiprocessing as mp
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info
from torch.utils.data._utils.collate import collate, default_collate_fn_map

from gevrm_cli.errors import ConfigError

log = logging.getLogger(__name__)

SLOT_BYTES = 64 << 20
"""Default slot size: 8 windows of 16 frames from 2 cameras at 200 px are 15 MB. Only the pages
a batch touches use memory; larger batches fall back to DataLoader's own transfer."""

_ALIGN = 64
_RINGS: weakref.WeakValueDictionary[int, _Ring] = weakref.WeakValueDictionary()
_RING_IDS = itertools.count()


class _Ring:
    """``workers × per_worker`` slots of ``slot_bytes`` in one anonymous MAP_SHARED mapping (it
    survives fork), and one flag byte per slot: a worker sets its own slots' flags (0 → 1), the
    main process clears them (1 → 0), so no lock is needed."""

    def __init__(self, workers: int, per_worker: int, slot_bytes: int) -> None:
        self.per_worker, self.slot_bytes = per_worker, slot_bytes
        self.mem = mmap.mmap(-1, workers * per_worker * slot_bytes)
        self.flags = mmap.mmap(-1, workers * per_worker)
        self.id = next(_RING_IDS)
        _RINGS[self.id] = self
        self._flat: torch.Tensor | None = None

    def take(self, worker: int) -> int | None:
        for s in range(worker * self.per_worker, (worker + 1) * self.per_worker):
            if self.flags[s] == 0:
                self.flags[s] = 1
                return s
        return None

    def release(self, slot: int) -> None:
        self.flags[slot] = 0

    def n_taken(self) -> int:
        return sum(self.flags[: len(self.flags)])

    def tensor(self, slot: int, offset: int, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        """A worker's writable view of ``shape`` at ``offset`` in ``slot``."""
        if self._flat is None:
            self._flat = torch.frombuffer(self.mem, dtype=torch.uint8)
        start = slot * self.slot_bytes + offset
        return self._flat[start : start + _nbytes(shape, dtype)].view(dtype).view(shape)


@dataclass(frozen=True)
class _Leaf:
    """A tensor's place in a slot."""

    offset: int
    shape: tuple[int, ...]
    dtype: torch.dtype


class _NoRoomError(Exception):
    """The batch does not fit in a slot."""


class _NotSlottableError(Exception):
    """A nested or sparse tensor: DataLoader's own collate says what it makes of these."""


def _nbytes(shape: tuple[int, ...], dtype: torch.dtype) -> int:
    return math.prod(shape) * dtype.itemsize


class _Placer:
    """Puts tensors one after another into a slot, 64-byte aligned."""

    def __init__(self, ring: _Ring, slot: int) -> None:
        self.ring, self.slot, self.used = ring, slot, 0

    def reserve(self, shape: tuple[int, ...], dtype: torch.dtype) -> tuple[_Leaf, torch.Tensor]:
        n = _nbytes(shape, dtype)
        if self.used + n > self.ring.slot_bytes:
            raise _NoRoomError
        leaf = _Leaf(self.used, shape, dtype)
        self.used += -(-n // _ALIGN) * _ALIGN
        return leaf, self.ring.tensor(self.slot, leaf.offset, shape, dtype)

    def stack(self, batch: list[torch.Tensor]) -> _Leaf:
        elem = batch[0]
        if elem.is_nested or elem.layout != torch.strided:
            raise _NotSlottableError
        leaf, view = self.reserve((len(batch), *elem.shape), elem.dtype)
        torch.stack(batch, 0, out=view)
        return leaf

    def put(self, t: torch.Tensor) -> _Leaf:
        if t.is_nested or t.layout != torch.strided:
            raise _NotSlottableError
        leaf, view = self.reserve(tuple(t.shape), t.dtype)
        view.copy_(t)
        return leaf

    def move(self, tree: Any) -> Any:
        """A custom collate's output with every CPU tensor copied into the slot."""
        return _map_tree(tree, self.put, lambda x: isinstance(x, torch.Tensor) and x.device.type == "cpu")

    def collate_map(self) -> dict[Any, Callable[..., Any]]:
        """default_collate's rules, with tensors (and the numbers it makes tensors of) stacked
        into the slot instead of a new shared-memory segment."""

        def tensor_fn(batch: list[torch.Tensor], *, collate_fn_map: Any = None) -> _Leaf:
            return self.stack(batch)

        def int_fn(batch: list[int], *, collate_fn_map: Any = None) -> _Leaf:
            return self.put(torch.tensor(batch))

        def float_fn(batch: list[float], *, collate_fn_map: Any = None) -> _Leaf:
            return self.put(torch.tensor(batch, dtype=torch.float64))

        m = dict(default_collate_fn_map)
        m[torch.Tensor], m[int], m[float] = tensor_fn, int_fn, float_fn
        return m


class _Received:
    """A batch in a slot, as the main process unpickles it. ``claim`` builds the tensors; a batch
    dropped unclaimed (an iterator shut down or reset with batches in flight) frees its slot."""

    def __init__(self, ring_id: int, slot: int, used: int, tree: Any) -> None:
        self.ring_id, self.slot, self.used, self.tree = ring_id, slot, used, tree
        self.claimed = False

    def claim(self) -> Any:
        ring = _RINGS[self.ring_id]
        self.claimed = True
        base = np.frombuffer(ring.mem, np.uint8, self.used, self.slot * ring.slot_bytes)
        # Every tensor below is a view of one storage that holds ``base``: the slot is free again
        # once the last of them (or of their views) is gone.
        weakref.finalize(base, ring.release, self.slot)
        flat = torch.from_numpy(base)
        return _build(self.tree, flat)

    def pin_memory(self) -> Any:
        """Called by DataLoader's pin-memory thread: pinned copies, and the slot is free at once."""
        return _pin(self.claim())

    def __del__(self) -> None:
        if not self.claimed:
            try:
                ring = _RINGS.get(self.ring_id)
            except (AttributeError, TypeError):  # interpreter shutdown: nothing left to free
                return
            if ring is not None:
                ring.release(self.slot)


def _received(ring_id: int, slot: int, used: int, tree: Any) -> _Received:
    return _Received(ring_id, slot, used, tree)


class _Sent:
    """What a worker returns for a batch in a slot: unpickles as :class:`_Received`."""

    def __init__(self, ring_id: int, slot: int, used: int, tree: Any) -> None:
        self.args = (ring_id, slot, used, tree)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return _received, self.args


def _map_tree(tree: Any, leaf: Callable[[Any], Any], is_leaf: Callable[[Any], bool]) -> Any:
    """``tree`` with ``leaf`` applied to its leaves, keeping mapping, namedtuple and tuple types
    as default_collate keeps them."""
    if is_leaf(tree):
        return leaf(tree)
    if isinstance(tree, dict):
        vals = {k: _map_tree(v, leaf, is_leaf) for k, v in tree.items()}
        if type(tree) is dict:
            return vals
        out = copy.copy(tree)  # an OrderedDict or other dict subclass stays one
        out.update(vals)
        return out
    if isinstance(tree, list):
        return [_map_tree(v, leaf, is_leaf) for v in tree]
    if isinstance(tree, tuple):
        vals = [_map_tree(v, leaf, is_leaf) for v in tree]
        return type(tree)(*vals) if hasattr(tree, "_fields") else tuple(vals)
    return tree


def _build(tree: Any, flat: torch.Tensor) -> Any:
    def leaf(x: _Leaf) -> torch.Tensor:
        return flat[x.offset : x.offset + _nbytes(x.shape, x.dtype)].view(x.dtype).view(x.shape)

    return _map_tree(tree, leaf, lambda x: isinstance(x, _Leaf))


def _pin(tree: Any) -> Any:
    return _map_tree(tree, lambda t: t.pin_memory(), lambda x: isinstance(x, torch.Tensor))


class _SlotCollate:
    """The collate_fn the workers run: the batch into one of this worker's free slots, else the
    usual collate."""

    def __init__(self, base: Callable[[list[Any]], Any] | None) -> None:
        self.base = base
        self.ring: _Ring | None = None  # set before the workers fork (SharedDataLoader.__iter__)
        self._warned = False

    def fallback(self, items: list[Any]) -> Any:
        return self.base(items) if self.base is not None else torch.utils.data.default_collate(items)

    def __call__(self, items: list[Any]) -> Any:
        info = get_worker_info()
        if info is None or self.ring is None:
            return self.fallback(items)
        slot = self.ring.take(info.id)
        if slot is None:  # the consumer still holds every batch this worker sent
            return self.fallback(items)
        placer = _Placer(self.ring, slot)
        try:
            if self.base is None:
                tree = collate(items, collate_fn_map=placer.collate_map())
            else:
                tree = placer.move(self.base(items))
        except _NoRoomError:
            self.ring.release(slot)
            if not self._warned:
                self._warned = True
                log.info(
                    "a batch does not fit a %d MiB shared slot; such batches use DataLoader's own "
                    "transfer (pass slot_bytes= to SharedDataLoader)",
                    self.ring.slot_bytes >> 20,
                )
            return self.fallback(items)
        except _NotSlottableError:
            self.ring.release(slot)
            return self.fallback(items)
        except BaseException:
            self.ring.release(slot)
            raise
        return _Sent(self.ring.id, slot, placer.used, tree)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def _keep_heap(slot_bytes: int) -> None:
    """glibc returns the top of the heap to the kernel whenever more than twice the last large
    block is free there; a worker freeing a whole batch of samples at once then page-faults every
    sample of the next batch in again (bench/README.md §2.8). Keep up to two slots' worth of freed
    heap in each worker."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest: below it, samples share the heap
        libc.mallopt(_M_TRIM_THRESHOLD, max(2 * slot_bytes, 64 << 20))
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


class _WorkerInit:
    def __init__(self, slot_bytes: int, user: Callable[[int], None] | None) -> None:
        self.slot_bytes, self.user = slot_bytes, user

    def __call__(self, worker_id: int) -> None:
        _keep_heap(self.slot_bytes)
        if self.user is not None:
            self.user(worker_id)


def _forks(context: Any) -> bool:
    """Whether DataLoader will fork its workers: the ring is inherited, it cannot be pickled. Where
    the default is spawn or forkserver (macOS, Python 3.14), this stays a plain DataLoader unless
    the caller asks for ``multiprocessing_context="fork"``."""
    if context is not None:
        return context == "fork" or getattr(context, "get_start_method", lambda: None)() == "fork"
    return (mp.get_start_method(allow_none=True) or mp.get_all_start_methods()[0]) == "fork"


class SharedDataLoader(DataLoader):
    """A DataLoader (same arguments) whose worker processes hand batches over through reused
    shared-memory slots (module docstring). ``slot_bytes``: the largest batch that goes through
    a slot; ``slots_per_worker``: defaults to prefetch_factor + 2, the batches a worker can have
    queued plus two the consumer may still hold."""

    def __init__(
        self,
        dataset: Dataset,
        *args: Any,
        slot_bytes: int = SLOT_BYTES,
        slots_per_worker: int | None = None,
        **kwargs: Any,
    ) -> None:
        workers = int(kwargs.get("num_workers", 0))
        if args:  # DataLoader's positional order is batch_size, shuffle, sampler, ...: keep it
            raise TypeError("SharedDataLoader takes its DataLoader arguments by keyword")
        if slot_bytes < 1:
            raise ConfigError("slot_bytes", slot_bytes, "must be >= 1")
        if slots_per_worker is not None and slots_per_worker < 1:
            raise ConfigError(
                "slots_per_worker", slots_per_worker, "must be >= 1 (None: prefetch_factor + 2)"
            )
        self.ring: _Ring | None = None
        self._slots: _SlotCollate | None = None
        if (
            workers > 0
            and _forks(kwargs.get("multiprocessing_context"))
            and not isinstance(dataset, IterableDataset)
        ):
            per = (
                slots_per_worker if slots_per_worker is not None else (kwargs.get("prefetch_factor") or 2) + 2
            )
            self._shape = (workers, per, int(slot_bytes))
            self._slots = _SlotCollate(kwargs.get("collate_fn"))
            kwargs["collate_fn"] = self._slots
            kwargs["worker_init_fn"] = _WorkerInit(int(slot_bytes), kwargs.get("worker_init_fn"))
        super().__init__(dataset, **kwargs)

    def __iter__(self) -> Iterator[Any]:  # type: ignore[override]
        if self._slots is None:
            return super().__iter__()
        if self.ring is None or not self.persistent_workers:
            # Workers fork when the iterator starts, so each set of workers gets a ring of its
            # own: an earlier iterator's workers (shut down with batches still queued, or still
            # running) can never write into slots this one hands out.
            try:
                self.ring = _Ring(*self._shape)
            except OSError as e:  # e.g. strict overcommit: DataLoader's own transfer still works
                log.warning(
                    "no shared-memory slots for the DataLoader workers (%s); using torch's transfer", e
                )
                self.ring = None
            self._slots.ring = self.ring
        if self.ring is None:
            return super().__iter__()
        return _claiming(super().__iter__(), self.ring)


def _claiming(it: Iterator[Any], ring: _Ring) -> Iterator[Any]:
    # ``ring`` stays referenced by this frame: a later iterator replaces the loader's ring, and
    # this iterator's batches must still find theirs.
    for b in it:
        yield b.claim() if isinstance(b, _Received) else b


__all__ = ["SLOT_BYTES", "SharedDataLoader"]
