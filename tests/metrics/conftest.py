"""Fixtures for the metrics tests: tiny generated-goals files built in code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from metrics_helpers import add_noise, natural_images, write_generated


@pytest.fixture(autouse=True)
def _one_thread():
    # Two shared cores: keep each test on one thread so parallel areas do not oversubscribe.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def tiny_generated(tmp_path: Path, rng: np.random.Generator) -> Path:
    """4 videos × 3 frames (1 condition frame) of 32×32: reference natural images, generated = noisy copies."""
    ref = natural_images(rng, 12, 32, 32).reshape(4, 3, 32, 32, 3)
    gen = add_noise(ref, 0.05, rng)
    gen[:, 0] = ref[:, 0]  # the condition frame is given, identical on both sides
    return write_generated(tmp_path / "goals.h5", gen, ref, condition_frames=1)
