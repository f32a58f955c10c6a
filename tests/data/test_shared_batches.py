"""SharedDataLoader: the same batches as torch's DataLoader, through reused shared-memory slots
that are never overwritten while a batch (or a view of it) is alive."""

from __future__ import annotations

import gc
from collections import OrderedDict, namedtuple
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from gevrm_cli.data.loader import GoalSpec, WindowDataset
from gevrm_cli.data.shared_batches import SharedDataLoader
from gevrm_cli.errors import ConfigError

Pair = namedtuple("Pair", "a b")


class Mixed(Dataset):
    """Every kind of leaf default_collate handles: tensors of several dtypes, numpy arrays,
    ints, floats, strings, nested dicts, tuples, namedtuples and an OrderedDict."""

    def __len__(self) -> int:
        return 37

    def __getitem__(self, i: int) -> dict[str, Any]:
        g = torch.Generator().manual_seed(i)
        return {
            "img": torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8, generator=g),
            "act": torch.randn(4, 7, generator=g),
            "mask": torch.rand(5, generator=g) > 0.5,
            "np": np.full((3,), i, np.int16),
            "n": i,
            "x": i / 7,
            "name": f"item {i}",
            "nest": {"t": (torch.full((2,), float(i)), i * 2), "p": Pair(torch.tensor([i]), f"{i}")},
            "od": OrderedDict(z=torch.tensor(float(i)), a=[i, i + 1]),
        }


def _equal(a: Any, b: Any) -> None:
    if isinstance(b, torch.Tensor):
        assert isinstance(a, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape
        assert torch.equal(a, b)
    elif isinstance(b, dict):
        assert type(a) is type(b) and list(a) == list(b)
        for k in b:
            _equal(a[k], b[k])
    elif isinstance(b, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            _equal(x, y)
    else:
        assert a == b


def _reference(ds: Dataset, **kw: Any) -> list[Any]:
    return list(DataLoader(ds, num_workers=0, **kw))


def _in_ring(t: torch.Tensor, loader: SharedDataLoader) -> bool:
    assert loader.ring is not None
    base = torch.frombuffer(loader.ring.mem, dtype=torch.uint8).data_ptr()
    return base <= t.data_ptr() < base + len(loader.ring.mem)


def test_same_batches_as_dataloader_through_slots() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=4, num_workers=2)
    got = []
    in_ring = 0
    for b in loader:
        in_ring += _in_ring(b["img"], loader) and _in_ring(b["nest"]["p"].a, loader)
        got.append(b)
        del b
    ref = _reference(ds, batch_size=4)
    assert len(got) == len(ref) == 10
    for a, b in zip(got, ref):
        _equal(a, b)
    # The consumer held every batch here, so only the first slots' worth went through the ring;
    # the rest fell back to torch's transfer, and nothing was overwritten (checked above).
    assert in_ring >= 2


def test_slots_are_reused_and_freed() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=4, num_workers=2)  # 2 × 4 slots for 10 batches
    ref = _reference(ds, batch_size=4)
    for _ in range(2):
        n = 0
        for k, b in enumerate(loader):
            _equal(b, ref[k])
            n += _in_ring(b["act"], loader)
            del b
        assert n == len(ref)  # batches dropped at once: every one went through a slot
    gc.collect()
    assert loader.ring is not None and loader.ring.n_taken() == 0


def test_a_kept_view_is_never_overwritten() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=2, num_workers=1, slots_per_worker=1, prefetch_factor=1)
    ref = _reference(ds, batch_size=2)
    kept = []
    for b in loader:
        kept.append(b["act"][0])  # a view: the storage (and so the slot) stays alive
        del b
    for v, r in zip(kept, ref):
        assert torch.equal(v, r["act"][0])


@pytest.mark.parametrize("persistent", [False, True])
def test_an_abandoned_epoch_leaks_no_slots(persistent: bool) -> None:
    ds = Mixed()
    loader = SharedDataLoader(
        ds, batch_size=2, num_workers=2, prefetch_factor=2, persistent_workers=persistent
    )
    ref = _reference(ds, batch_size=2)
    it = iter(loader)
    _equal(next(it), ref[0])  # more batches are in flight when the epoch is abandoned
    del it
    n = 0
    for k, b in enumerate(loader):  # a new epoch: new workers, or the same ones reset
        _equal(b, ref[k])
        n += _in_ring(b["act"], loader)
        del b
    assert n == len(ref)
    gc.collect()
    assert loader.ring is not None and loader.ring.n_taken() == 0


def test_batch_larger_than_a_slot_falls_back() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=4, num_workers=1, slot_bytes=256)  # one image is 384 bytes
    got = list(loader)
    assert not any(_in_ring(b["img"], loader) for b in got)
    for a, b in zip(got, _reference(ds, batch_size=4)):
        _equal(a, b)


def _pairs(items: list[dict[str, Any]]) -> tuple[torch.Tensor, list[str]]:
    return torch.stack([x["act"] for x in items]) * 2, [x["name"] for x in items]


def test_custom_collate_output_goes_through_slots() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=3, num_workers=2, collate_fn=_pairs)
    ref = _reference(ds, batch_size=3, collate_fn=_pairs)
    n = 0
    for k, (t, names) in enumerate(loader):
        assert torch.equal(t, ref[k][0]) and names == ref[k][1]
        n += _in_ring(t, loader)
        del t
    assert n >= 1


def test_without_workers_it_is_a_plain_dataloader() -> None:
    loader = SharedDataLoader(Mixed(), batch_size=5)
    assert loader.ring is None
    for a, b in zip(loader, _reference(Mixed(), batch_size=5)):
        _equal(a, b)
    with pytest.raises(TypeError, match="keyword"):
        SharedDataLoader(Mixed(), 5)  # type: ignore[misc]
    with pytest.raises(ConfigError, match="slots_per_worker"):
        SharedDataLoader(Mixed(), batch_size=5, num_workers=1, slots_per_worker=0)
    with pytest.raises(ConfigError, match="slot_bytes"):
        SharedDataLoader(Mixed(), batch_size=5, num_workers=1, slot_bytes=0)


def test_window_dataset_batches_match(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=4, keys=("rel_actions",), goal=GoalSpec("fixed", offset=3))
    idx = list(range(0, len(ds), 7))
    sub = torch.utils.data.Subset(ds, idx)
    loader = SharedDataLoader(sub, batch_size=4, num_workers=2, persistent_workers=True)
    ref = _reference(sub, batch_size=4)
    for _ in range(2):  # persistent workers: the second epoch reuses the same slots
        for a, b in zip(loader, ref):
            _equal(a, b)


def test_trainer_batches_with_workers_match_in_process() -> None:
    from gevrm_cli.train.batches import Batches
    from gevrm_cli.train.config import TrainConfig
    from gevrm_cli.train.distributed import DistInfo

    def first(workers: int, n: int = 14) -> list[Any]:
        cfg = TrainConfig(batch_size=4, num_workers=workers, seed=3)
        it = iter(Batches(Mixed(), cfg, DistInfo()))
        return [next(it) for _ in range(n)]  # 9 batches per epoch: crosses into the second

    for a, b in zip(first(2), first(0)):
        _equal(a, b)


def test_two_live_iterators_keep_their_own_slots() -> None:
    ds = Mixed()
    loader = SharedDataLoader(ds, batch_size=4, num_workers=1)
    ref = _reference(ds, batch_size=4)
    it1 = iter(loader)
    it2 = iter(loader)  # a new ring for new workers; it1's batches still come from the old one
    for k in range(len(ref)):
        _equal(next(it1), ref[k])
        _equal(next(it2), ref[k])


def test_spawned_workers_get_a_plain_dataloader() -> None:
    loader = SharedDataLoader(Mixed(), batch_size=4, num_workers=1, multiprocessing_context="spawn")
    assert loader.ring is None and loader._slots is None
