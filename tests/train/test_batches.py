"""Trainer batches through DataLoader workers: per-sample seeds make them independent of the number
of workers and exactly resumable mid-epoch."""

from __future__ import annotations

import random
from itertools import islice

import numpy as np
import torch
from torch.utils.data import Dataset

from gevrm_cli.train.batches import Batches
from gevrm_cli.train.config import TrainConfig
from gevrm_cli.train.distributed import DistInfo


class Noisy(Dataset):
    """A sample that draws from all three global RNGs, as augmentations and goal relabelling do."""

    def __len__(self) -> int:
        return 21

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {
            "i": torch.tensor(i),
            "t": torch.randint(0, 10**6, (2,)),
            "n": torch.tensor(np.random.randint(0, 10**6)),
            "r": torch.tensor(random.randrange(10**6)),
        }


def _take(workers: int, n: int, epoch: int = 0, offset: int = 0) -> list[dict[str, torch.Tensor]]:
    b = Batches(Noisy(), TrainConfig(batch_size=4, num_workers=workers, seed=5), DistInfo())
    b.epoch, b.offset = epoch, offset
    return [{k: v.clone() for k, v in x.items()} for x in islice(iter(b), n)]


def _same(a: list[dict[str, torch.Tensor]], b: list[dict[str, torch.Tensor]]) -> bool:
    return len(a) == len(b) and all(all(torch.equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


def test_batches_do_not_depend_on_the_number_of_workers() -> None:
    one, two = _take(1, 8), _take(2, 8)  # 5 batches per epoch: crosses into the second
    assert _same(one, two)
    assert not torch.equal(one[0]["t"], one[5]["t"])  # a new epoch draws afresh


def test_resume_mid_epoch_with_workers_is_exact() -> None:
    straight = _take(2, 8)
    resumed = _take(2, 5, epoch=0, offset=3)
    assert _same(straight[3:], resumed)
    # the draws vary between samples of a batch (each has its own seed)
    assert len({int(v) for v in straight[0]["n"]}) == 4
