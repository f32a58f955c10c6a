"""Direct camera reads (memory map + c-blosc) return exactly what h5py returns, for every layout
they accept, and step aside for the rest."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from gevrm_cli.data.chunks import FileMap, blosc_lib, direct_camera
from gevrm_cli.data.codecs import filter_kwargs
from gevrm_cli.data.loader import WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import DatasetFormatError


def _frames(n: int, h: int = 12, w: int = 10, seed: int = 0) -> np.ndarray:
    # smooth images (Blosc compresses them) with a noisy band (so chunks differ)
    rng = np.random.default_rng(seed)
    base = (np.arange(h * w * 3).reshape(h, w, 3) // 7).astype(np.uint8)
    x = np.repeat(base[None], n, 0).copy()
    x[:, :3] = rng.integers(0, 255, (n, 3, w, 3), dtype=np.uint8)
    x += np.arange(n, dtype=np.uint8)[:, None, None, None]
    return x


def _write(path: Path, frames: np.ndarray, chunks: tuple[int, ...] | None, **kw: object) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("cam", data=frames, chunks=chunks, **kw)


LAYOUTS = {
    "lz4 4-frame chunks": ((4, 12, 10, 3), filter_kwargs("lz4")),
    "zstd 3-frame chunks": ((3, 12, 10, 3), filter_kwargs("zstd")),
    "none chunked": ((5, 12, 10, 3), {}),
    "contiguous": (None, {}),
}


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_direct_reads_equal_h5py(tmp_path: Path, layout: str) -> None:
    chunks, kw = LAYOUTS[layout]
    x = _frames(23)  # 23 rows: the last chunk is partial for every chunk size above
    _write(tmp_path / "a.h5", x, chunks, **kw)
    fm = FileMap(tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "r") as f:
        d = direct_camera(f["cam"], fm)
        assert d is not None
        for start, count, step in [
            (0, 23, 1),
            (3, 16, 1),
            (7, 1, 1),
            (22, 1, 1),
            (1, 6, 3),
            (0, 8, 3),
            (5, 0, 1),
        ]:
            want = x[start : start + (count - 1) * step + 1 : step] if count else x[:0]
            np.testing.assert_array_equal(d.read_hwc(start, count, step), want)
            np.testing.assert_array_equal(d.read_chw(start, count, step), want.transpose(0, 3, 1, 2))
        with pytest.raises(IndexError):
            d.read_chw(20, 4)
    fm.close()


def test_blosc_chunks_stored_raw_are_read_raw(tmp_path: Path) -> None:
    # incompressible chunks: the optional Blosc filter is skipped for them (filter mask bit 0)
    x = np.random.default_rng(1).integers(0, 256, (9, 12, 10, 3), dtype=np.uint8)
    x[4:8] = 7  # one compressible chunk among raw ones
    _write(tmp_path / "r.h5", x, (4, 12, 10, 3), **filter_kwargs("lz4"))
    with h5py.File(tmp_path / "r.h5", "r") as f:
        d = direct_camera(f["cam"], FileMap(tmp_path / "r.h5"))
        assert d is not None and d.raw[0] and not d.raw[1]
        np.testing.assert_array_equal(d.read_hwc(0, 9), x)


def test_other_layouts_are_left_to_h5py(tmp_path: Path) -> None:
    x = _frames(8)
    fm = FileMap(tmp_path / "o.h5")
    with h5py.File(tmp_path / "o.h5", "w") as f:
        f.create_dataset("gzip", data=x, chunks=(4, 12, 10, 3), **filter_kwargs("gzip"))
        f.create_dataset("part", data=x, chunks=(4, 6, 10, 3))  # chunks split frames
        f.create_dataset("empty", (8, 12, 10, 3), np.uint8, chunks=(4, 12, 10, 3))  # nothing written
        f.create_dataset("f32", data=x.astype(np.float32), chunks=(4, 12, 10, 3))
    with h5py.File(tmp_path / "o.h5", "r") as f:
        assert all(direct_camera(f[k], fm) is None for k in ("gzip", "part", "empty", "f32"))


def test_damaged_blosc_chunk_is_a_format_error(tmp_path: Path) -> None:
    x = _frames(8)
    p = tmp_path / "bad.h5"
    _write(p, x, (4, 12, 10, 3), **filter_kwargs("lz4"))
    with h5py.File(p, "r") as f:
        d = direct_camera(f["cam"], FileMap(p))
        assert d is not None and not d.raw[1]
        off = int(d.offsets[1])
    raw = bytearray(p.read_bytes())
    raw[off + 4 : off + 8] = (10**6).to_bytes(4, "little")  # header: decompressed size
    p.write_bytes(bytes(raw))
    with h5py.File(p, "r") as f:
        d = direct_camera(f["cam"], FileMap(p))
        np.testing.assert_array_equal(d.read_hwc(0, 4), x[:4])  # chunk 0 is intact
        with pytest.raises(DatasetFormatError, match="Blosc chunk 1"):
            d.read_hwc(2, 4)


def test_reader_and_loader_use_direct_reads(calvin_h5: Path) -> None:
    assert blosc_lib() is not None  # hdf5plugin's filter library exports c-blosc
    with GevrmFile(calvin_h5) as f:
        ds = f.open_camera("rgb_static", 16)
        assert f.direct(ds) is not None
        h5 = f._cam("rgb_static")[10:26]
        np.testing.assert_array_equal(f.read_frames("rgb_static", 10, 26), h5)
        np.testing.assert_array_equal(f.read_chw(ds, 10, 26), h5.transpose(0, 3, 1, 2))


def test_forked_workers_reopen_the_file(calvin_h5: Path) -> None:
    ds = WindowDataset(calvin_h5, window=8, keys=("rel_actions",))
    first = ds[5]  # the parent opens the file before the workers fork
    dl = torch.utils.data.DataLoader(
        torch.utils.data.Subset(ds, [5, 30, 70]),
        batch_size=None,
        num_workers=2,
        multiprocessing_context="fork",
    )
    got = list(dl)
    assert torch.equal(got[0]["rgb_static"], first["rgb_static"])
    for s, i in zip(got, [5, 30, 70]):
        assert torch.equal(s["rgb_static"], ds[i]["rgb_static"])
        assert s["row"] == ds[i]["row"]
