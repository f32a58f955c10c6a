"""Policy tests run their tiny models on one intra-op thread."""

from __future__ import annotations

import pytest

from gevrm_cli.utils import one_torch_thread


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: intra-op threads only oversubscribe them for these tiny models.
    with one_torch_thread():
        yield
