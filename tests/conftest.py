"""Shared fixtures: small format-faithful datasets built in code."""

from __future__ import annotations

from pathlib import Path

import pytest

from gevrm_cli.testing.calvin import make_calvin_split


@pytest.fixture(scope="session")
def calvin_split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CALVIN training folder: 2 segments (60 + 72 frames), 4 language windows, scene D."""
    return make_calvin_split(tmp_path_factory.mktemp("calvin") / "training")


@pytest.fixture(scope="session")
def calvin_h5(calvin_split: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin

    out = tmp_path_factory.mktemp("h5") / "calvin.h5"
    ingest_calvin(calvin_split, CalvinOptions(out=out))
    return out
