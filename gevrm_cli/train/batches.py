"""Endless, exactly resumable batches for the trainer (epoch order from a seeded DistributedSampler)."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from gevrm_cli.data.shared_batches import SharedDataLoader
from gevrm_cli.errors import GevrmError
from gevrm_cli.train.config import TrainConfig
from gevrm_cli.train.distributed import DistInfo


class Batches:
    """Endless batches over epochs; ``position`` = (epoch, batches consumed in it), for exact resume.

    Each epoch's order comes from a DistributedSampler seeded by (seed, epoch), so a run resumed at
    (epoch, k) sees exactly the batches the uninterrupted run would have seen.
    """

    def __init__(
        self, data: Dataset | DataLoader, cfg: TrainConfig, info: DistInfo, collate_fn: Any = None
    ) -> None:
        self.cfg, self.info = cfg, info
        self.loader = data if isinstance(data, DataLoader) else None
        self.dataset = data.dataset if isinstance(data, DataLoader) else data
        self.collate_fn = collate_fn
        self.epoch, self.offset = 0, 0
        n = len(self.dataset)  # type: ignore[arg-type]
        if n == 0:
            why = getattr(self.dataset, "selection_report", None)
            raise GevrmError(
                "training data has no samples"
                + (
                    f": {why() if callable(why) else why}"
                    if why
                    else " (check the data filters in the recipe)"
                )
            )
        per_rank = math.ceil(n / info.world_size)
        self.drop_last = per_rank >= cfg.batch_size
        self.batches_per_epoch = per_rank // cfg.batch_size if self.drop_last else 1
        if self.loader is not None:
            self.batches_per_epoch = len(self.loader)

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        sampler = DistributedSampler(
            self.dataset,  # type: ignore[arg-type]
            num_replicas=self.info.world_size,
            rank=self.info.rank,
            shuffle=self.cfg.shuffle,
            seed=self.cfg.seed,
        )
        sampler.set_epoch(epoch)
        idx = list(sampler)
        bs = self.cfg.batch_size
        batches = [idx[i : i + bs] for i in range(0, len(idx), bs)]
        if self.drop_last and batches and len(batches[-1]) < bs:
            batches.pop()
        return batches

    def __iter__(self) -> Iterator[Any]:
        while True:
            if self.loader is not None:
                it: Any = self._user_loader_epoch()
            else:
                batches: list[list[Any]] = self._epoch_batches(self.epoch)
                data: Any = self.dataset
                if self.cfg.num_workers > 0:
                    data, batches = _SeededSamples(self.dataset), self._seeded(batches)
                gen = torch.Generator().manual_seed(self.cfg.seed * 100003 + self.epoch)
                # SharedDataLoader: workers hand batches over through reused shared-memory slots
                # (torch's fresh segment per batch capped loading at a fraction of a memcpy).
                it = SharedDataLoader(
                    data,
                    batch_sampler=batches[self.offset :],  # type: ignore[arg-type]
                    num_workers=self.cfg.num_workers,
                    collate_fn=self.collate_fn,
                    generator=gen,  # keeps DataLoader's seed draw off the global RNG (exact resume)
                    pin_memory=self.info.device.type == "cuda",
                )
            for batch in it:
                self.offset += 1
                yield batch
            self.epoch, self.offset = self.epoch + 1, 0

    def _seeded(self, batches: list[list[int]]) -> list[list[tuple[int, int]]]:
        """Each sample with a seed of its own, from (seed, rank, epoch, place in the epoch)."""
        base = np.random.SeedSequence([self.cfg.seed, self.info.rank, self.epoch])
        seeds = base.generate_state(sum(len(b) for b in batches), np.uint64)
        out, k = [], 0
        for b in batches:
            out.append([(i, int(seeds[k + j])) for j, i in enumerate(b)])
            k += len(b)
        return out

    def _user_loader_epoch(self) -> Iterator[Any]:
        assert self.loader is not None
        sampler = getattr(self.loader, "sampler", None)
        if hasattr(sampler, "set_epoch"):
            sampler.set_epoch(self.epoch)  # type: ignore[union-attr]
        it = iter(self.loader)
        for _ in range(self.offset):  # a user-built loader can only be fast-forwarded by reading
            next(it, None)
        yield from it


def to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [to_device(v, device) for v in batch]
    if isinstance(batch, tuple):
        return tuple(to_device(v, device) for v in batch)
    return batch


def batch_len(batch: Any, default: int) -> int:
    if isinstance(batch, torch.Tensor):
        return int(batch.shape[0])
    if isinstance(batch, dict):
        for v in batch.values():
            if isinstance(v, torch.Tensor):
                return int(v.shape[0])
    if isinstance(batch, (list, tuple)) and batch and isinstance(batch[0], torch.Tensor):
        return int(batch[0].shape[0])
    return default


class _SeededSamples(Dataset):
    """Seeds a worker's RNGs from the sample's own seed before reading it.

    A sample that draws randomness (PolicyDataset's goal offset, random crops) from the global RNG
    would otherwise draw from its worker's stream, which depends on the number of workers and
    restarts when a run resumes mid-epoch: with it, resume with workers is exact and the batches do
    not depend on how many workers there are. Only the worker path goes through it; a run without
    workers draws from the trainer's RNG as before.
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int]) -> Any:
        i, seed = key
        torch.default_generator.manual_seed(seed)
        np.random.seed(seed % 2**32)
        random.seed(seed)
        return self.dataset[i]
