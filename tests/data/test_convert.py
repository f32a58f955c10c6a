"""`gevrm convert`: re-encoded cameras, everything else kept, outputs that plain h5py can open."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data import convert as convert_mod
from gevrm_cli.data.convert import convert_dataset
from gevrm_cli.data.filters import plugin_filters
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError
from tests.data.ingest_helpers import h5_contents

CHANGED_ATTRS = {"codec", "jpeg_quality", "converted"}


def _plain_h5py_reads(path: Path) -> subprocess.CompletedProcess[str]:
    """Read a camera frame in a fresh interpreter that never imports hdf5plugin."""
    env = {k: v for k, v in os.environ.items() if k != "HDF5_PLUGIN_PATH"}
    code = f"import h5py; f = h5py.File({str(path)!r}); print(f['cameras/rgb_static'][3].sum())"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)


def test_lossless_conversion_keeps_every_array_and_attribute(calvin_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "gzip.h5"
    s = convert_dataset(calvin_h5, out, "gzip", verify=True)
    assert s["verified"]["ok"] and s["plugins_needed"] == [] and s["from_codec"] == "lz4"
    a, b = h5_contents(calvin_h5), h5_contents(out)
    assert a.keys() == b.keys()
    for k in a:
        if k == "attrs":
            continue
        assert a[k].shape == b[k].shape and (a[k] == b[k]).all(), k
    for k, v in a["attrs"].items():
        if k not in CHANGED_ATTRS:
            assert np.array_equal(np.asarray(v), np.asarray(b["attrs"][k])), k
    with h5py.File(out) as f:
        assert f.attrs["codec"] == "gzip" and f["cameras/rgb_static"].attrs["codec"] == "gzip"
        assert f["cameras/rgb_static"].compression == "gzip"
        assert json.loads(f.attrs["converted"])["from_codec"] == "lz4"
        assert plugin_filters(f) == {}
    with h5py.File(calvin_h5) as f:
        assert set(plugin_filters(f)) == {"blosc"}
    assert not out.with_name(out.name + ".partial").exists()

    # The point of the command: a script without `import hdf5plugin` opens the gzip file only.
    ok = _plain_h5py_reads(out)
    assert ok.returncode == 0, ok.stderr
    with open_dataset(calvin_h5) as ds:
        assert int(ok.stdout) == int(ds.read_frames("rgb_static", 3, 4).sum())
    fails = _plain_h5py_reads(calvin_h5)
    assert fails.returncode != 0 and "read data" in fails.stderr  # "can't open directory ...plugin"


def test_rechunk_and_jpeg_round_trip(calvin_h5: Path, tmp_path: Path) -> None:
    c8 = tmp_path / "c8.h5"
    convert_dataset(calvin_h5, c8, "lz4", chunk_frames=8, verify=True)
    with h5py.File(c8) as f:
        assert f["cameras/rgb_static"].chunks[0] == 8
    jpg, back = tmp_path / "j.h5", tmp_path / "back.h5"
    s = convert_dataset(calvin_h5, jpg, "jpeg", jpeg_quality=90, verify=True)
    assert all(v > 28 for v in s["verified"]["psnr"].values()), s["verified"]["psnr"]
    assert s["plugins_needed"] == []  # low-dim arrays in gzip, not zstd
    convert_dataset(jpg, back, "none", verify=True)  # decoded JPEG frames stored losslessly, exactly
    with open_dataset(jpg) as a, open_dataset(back) as b, open_dataset(calvin_h5) as c:
        assert b.camera_info("rgb_static")["codec"] == "none"
        assert np.array_equal(a.read_frames("rgb_static", 0, 20), b.read_frames("rgb_static", 0, 20))
        assert np.array_equal(a.read("rel_actions"), c.read("rel_actions"))
        assert a.lang.ann == c.lang.ann and a.stats == c.stats


def test_verification_catches_a_changed_frame(calvin_h5: Path, tmp_path: Path) -> None:
    out = tmp_path / "g.h5"
    convert_dataset(calvin_h5, out, "gzip")
    with h5py.File(out, "r+") as f:
        f["cameras/rgb_gripper"][5, 0, 0, 0] ^= 1
    check = convert_mod.verify_conversion(calvin_h5, out, "gzip")
    assert not check["ok"] and check["problems"] == ["cameras/rgb_gripper: frame 5 differs from the source"]


def test_failed_conversion_leaves_nothing(
    calvin_h5: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "x.h5"

    def boom(*a: object, **k: object) -> None:
        raise DatasetFormatError("cam", "simulated failure")

    monkeypatch.setattr(convert_mod, "encode_frames", boom)
    with pytest.raises(DatasetFormatError, match="simulated failure"):
        convert_dataset(calvin_h5, out, "jpeg")
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()


def test_cli_convert_and_info_name_the_plugin(
    calvin_h5: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "n.h5"
    assert run(["convert", str(calvin_h5), "--out", str(out), "--codec", "none", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["codec"] == "none" and s["bytes_out"] > s["bytes_in"]
    assert run(["convert", str(calvin_h5), "--out", str(out), "--codec", "none"]) == 2
    assert "output exists" in capsys.readouterr().err
    assert run(["convert", str(calvin_h5), "--out", str(tmp_path / "y.h5"), "--codec", "webp"]) == 2
    assert "--codec='webp'" in capsys.readouterr().err
    assert run(["info", str(calvin_h5), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["filter_plugins"]["blosc"]["needs"] == "import hdf5plugin"
    assert run(["info", str(out)]) == 0
    assert "none (any HDF5 tool reads it)" in capsys.readouterr().out
