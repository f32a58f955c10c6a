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


@pytest.fixture
def fake_t5(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A 32-wide T5 folder in the published layout; T5TextEncoder replaced by the counting stand-in."""
    from gevrm_cli.models import planner as planner_mod
    from gevrm_cli.testing.t5 import FakeT5Encoder, write_fake_t5

    monkeypatch.setattr(FakeT5Encoder, "loads", 0)
    monkeypatch.setattr(FakeT5Encoder, "encoded", [])
    monkeypatch.setattr(planner_mod, "T5TextEncoder", FakeT5Encoder)
    return write_fake_t5(tmp_path / "t5", d_model=32)
