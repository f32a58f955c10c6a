"""The direct npz reader returns what np.load returns, refuses object arrays, reports damage with
the file's name, and hands anything unusual back to np.load."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.data.npz import read_members
from gevrm_cli.data.safe_pickle import load_npz
from gevrm_cli.errors import DatasetFormatError


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "rgb_static": rng.integers(0, 255, (20, 24, 3), dtype=np.uint8),
        "actions": rng.normal(size=7),
        "depth": rng.uniform(size=(6, 5)).astype(np.float32),
        "fortran": np.asfortranarray(rng.normal(size=(3, 4))),
        "scalar": np.float64(2.5),
        "empty": np.zeros((0, 3), np.int64),
        "flags": np.array([True, False]),
        "big_endian": np.arange(4, dtype=">i4"),
        "text": np.array(["open", "drawer"]),
        "record": np.zeros(2, dtype=[("x", "<f4"), ("y", "<i2")]),  # a list descr: literal_eval
    }


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed], ids=["stored", "deflated"])
def test_equals_np_load_for_every_dtype_and_layout(tmp_path: Path, save: object) -> None:
    path = tmp_path / "f.npz"
    save(path, **_arrays())  # type: ignore[operator]
    got = read_members(path)
    assert got is not None
    with np.load(path) as z:
        assert list(got) == z.files
        for k in z.files:
            ref = z[k]
            assert got[k].dtype == ref.dtype and got[k].shape == ref.shape, k
            np.testing.assert_array_equal(got[k], ref)
            assert got[k].flags.f_contiguous == ref.flags.f_contiguous and got[k].flags.writeable, k
    assert list(read_members(path, ["depth", "actions"])) == ["actions", "depth"]  # member order
    assert list(load_npz(path, ["depth", "missing"])) == ["depth"]


def test_object_arrays_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.npz"
    np.savez(path, ok=np.zeros(2), obj=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DatasetFormatError, match=r"evil\.npz.*pickled objects \(refused\)"):
        read_members(path)
    with pytest.raises(DatasetFormatError, match=r"evil\.npz.*pickled objects \(refused\)"):
        load_npz(path)
    assert list(load_npz(path, ["ok"])) == ["ok"]  # the unread member does not matter


def test_damage_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "episode_0000007.npz"
    np.savez_compressed(path, rgb_static=np.arange(5000, dtype=np.uint16).reshape(50, 100) % 251)
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("rgb_static.npy")
    body = info.header_offset + 30 + len(info.filename) + len(info.extra) + 40
    data[body] ^= 0xFF  # inside the deflate stream
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetFormatError, match=r"episode_0000007\.npz: corrupt or truncated npz"):
        load_npz(path)
    path.write_bytes(bytes(data[: len(data) // 2]))  # no central directory left: np.load decides
    assert read_members(path) is None
    with pytest.raises(DatasetFormatError, match=r"episode_0000007\.npz: corrupt or truncated npz"):
        load_npz(path)


def test_stored_member_with_a_bad_crc_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "f.npz"
    np.savez(path, a=np.arange(64, dtype=np.uint8))
    data = bytearray(path.read_bytes())
    i = data.index(bytes(range(10, 20)))
    data[i] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetFormatError, match="bad CRC-32 in member a.npy"):
        read_members(path)


def test_unusual_files_go_to_np_load(tmp_path: Path) -> None:
    path = tmp_path / "mixed.npz"
    np.savez(path, a=np.ones(3))
    with zipfile.ZipFile(path, "a") as z:
        z.writestr("notes.txt", b"not an array")  # np.load hands such members back as bytes
    assert read_members(path) is None
    bz = tmp_path / "bz.npz"
    with zipfile.ZipFile(bz, "w", compression=zipfile.ZIP_BZIP2) as z:
        z.writestr("a.npy", b"")  # another compression method
    assert read_members(bz) is None
    not_zip = tmp_path / "plain.npz"
    not_zip.write_bytes(b"\x93NUMPY not a zip at all")
    assert read_members(not_zip) is None
