"""Format checks: files that are not ours or of an unknown version are refused with a reason."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError


def test_foreign_and_future_files_are_refused(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(DatasetFormatError, match="not a gevrm dataset"):
        open_dataset(tmp_path / "foreign.h5")
    with h5py.File(tmp_path / "future.h5", "w") as f:
        f.attrs["format"] = "gevrm-dataset"
        f.attrs["format_version"] = 99
    with pytest.raises(DatasetFormatError, match="format version 99 is not supported"):
        open_dataset(tmp_path / "future.h5")
    with pytest.raises(DatasetFormatError, match="file not found"):
        open_dataset(tmp_path / "missing.h5")


def test_writer_streams_episodes_and_info_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    w = DatasetWriter(tmp_path / "t.h5", source_format="teleop", fps=5, codec="gzip")
    for e in range(3):
        n = 10 + e
        w.add_episode(
            {"actions": rng.normal(size=(n, 7)).astype(np.float32)},
            {"cam0": rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8)},
            source=f"t{e}",
            scene="lab",
        )
        w.add_lang(e, w.n_frames - n, w.n_frames, f"task {e}", "t")
    with pytest.raises(DatasetFormatError, match="mismatched array lengths"):
        w.begin_episode()
        w.append({"actions": np.zeros((3, 7), np.float32)}, {"cam0": np.zeros((4, 8, 8, 3), np.uint8)})
    w.end_episode()
    w.finalize()
    assert run(["info", str(tmp_path / "t.h5"), "--json", "--validate"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["episodes"] == 3 and s["frames"] == 33 and s["language_windows"] == 3
    assert s["validation"]["ok"] and s["cameras"]["cam0"]["codec"] == "gzip"
    assert s["scenes"] == {"lab": 3}


def test_validate_catches_inconsistent_index(calvin_h5: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_bytes(calvin_h5.read_bytes())
    with h5py.File(bad, "r+") as f:
        f["lang/end"][0] = 10_000
    assert run(["info", str(bad), "--validate", "--json"]) == 2
