"""Chunks written without HDF5's cache (ChunkAppender) land in the file as h5py's own writes
would: same values, readable by h5py and by the direct reader, across commits and a resume; and
what workers hand the writer (spilled arrays, all-zero cameras as a shape)."""

from __future__ import annotations

import functools
import itertools
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import pytest

from gevrm_cli.data.appender import BLOSC_MAX_OVERHEAD, ChunkAppender, blosc_params, compress_chunk
from gevrm_cli.data.chunks import FileMap, direct_camera
from gevrm_cli.data.codecs import filter_kwargs
from gevrm_cli.data.ingest import transfer
from gevrm_cli.data.ingest.blocks import Block, Piece
from gevrm_cli.data.stats import all_zero
from gevrm_cli.data.writer import DatasetWriter


def _frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (n, 1, 1, 3), dtype=np.uint8)  # compressible, different per frame
    return np.ascontiguousarray(
        np.broadcast_to(base, (n, 6, 5, 3)) + rng.integers(0, 3, (n, 6, 5, 3), dtype=np.uint8)
    )


def _dataset(f: h5py.File, codec: str) -> h5py.Dataset:
    return f.create_dataset(
        "cam",
        (0, 6, 5, 3),
        dtype=np.uint8,
        maxshape=(None, 6, 5, 3),
        chunks=(4, 6, 5, 3),
        **filter_kwargs(codec),
    )


@pytest.mark.parametrize("threads", [0, 2], ids=["inline", "2 threads"])
@pytest.mark.parametrize("codec", ["lz4", "zstd", "none"])
def test_appender_matches_h5py_across_flushes_and_a_resume(tmp_path: Path, codec: str, threads: int) -> None:
    data = _frames(41)
    cuts = [0, 3, 4, 9, 10, 21, 22, 23, 35, 41]  # blocks of 3, 1, 5, 1, 11, 1, 1, 12, 6 rows
    path = tmp_path / "a.h5"
    pool = ThreadPoolExecutor(threads) if threads else None
    with h5py.File(path, "w") as f:
        ds = _dataset(f, codec)
        app = ChunkAppender.for_dataset(ds, pool)
        assert app is not None and app.params == blosc_params(ds)
        for k, (a, b) in enumerate(itertools.pairwise(cuts)):
            if k == 5:  # a resume: a fresh appender must pick up the stored partial chunk
                app.flush()
                app = ChunkAppender.for_dataset(ds, pool)
                assert app is not None
            ds.resize(b, axis=0)
            app.append(a, data[a:b])
            if k % 2:
                app.flush()  # a commit in the middle of a chunk
        app.flush()
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["cam"][...], data)
        fmap = FileMap(path)
        direct = direct_camera(f["cam"], fmap)
        assert direct is not None
        np.testing.assert_array_equal(direct.read_hwc(0, 41), data)
        fmap.close()


def test_threaded_appender_reuses_a_bounded_ring_of_buffers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Compression threads finishing out of order never see a buffer reused under them: chunks
    write their own bytes, while the outputs (and carry copies) come from a fixed ring."""
    import random

    from gevrm_cli.data import appender

    real = appender.compress_chunk
    rnd = random.Random(0)

    def jittered(*args: object) -> np.ndarray:
        time.sleep(rnd.random() * 0.002)  # threads finish in a shuffled order
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(appender, "compress_chunk", jittered)
    data = _frames(403)
    cuts = [0, 2, 201, 202, 403]  # long blocks (many chunks in flight) and carried chunks
    with ThreadPoolExecutor(3) as pool, h5py.File(tmp_path / "r.h5", "w") as f:
        ds = _dataset(f, "lz4")
        app = ChunkAppender.for_dataset(ds, pool)
        assert app is not None
        for a, b in itertools.pairwise(cuts):
            ds.resize(b, axis=0)
            app.append(a, data[a:b])
        app.flush()
        np.testing.assert_array_equal(ds[...], data)
        assert len(app._ring) == app._max_pending + 2 and app._ring_next >= 100


def test_appender_declines_other_filters(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "g.h5", "w") as f:
        assert ChunkAppender.for_dataset(_dataset(f, "gzip")) is None


def test_compress_chunk_never_grows_past_the_reserved_overhead() -> None:
    noise = np.random.default_rng(0).integers(0, 256, (4, 6, 5, 3), dtype=np.uint8)  # incompressible
    out = compress_chunk(noise, (b"lz4", 5, 1))
    assert len(out) <= noise.nbytes + BLOSC_MAX_OVERHEAD
    with pytest.raises(ValueError, match="need"):
        compress_chunk(noise, (b"lz4", 5, 1), np.empty(noise.nbytes, np.uint8))
    np.testing.assert_array_equal(compress_chunk(noise, None), noise.reshape(-1))


def test_writer_direct_chunks_and_an_all_zero_camera(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path / "w.h5", source_format="teleop", fps=5, codec="lz4")
    data = _frames(13)
    for a, b in ((0, 5), (5, 6), (6, 13)):
        w.add_episode(
            {"actions": np.zeros((b - a, 7), np.float32)},
            {"cam": data[a:b], "dummy": np.zeros_like(data[a:b])},
        )
        w.commit()
    w.finalize()
    with h5py.File(tmp_path / "w.h5", "r") as f:
        np.testing.assert_array_equal(f["cameras/cam"][...], data)
        assert not f["cameras/dummy"][...].any()
        st = json.loads(f.attrs["stats"])
        assert st["cameras/dummy"]["all_zero"] and "all_zero" not in st["cameras/cam"]
        np.testing.assert_array_equal(f["episodes/start"][...], [0, 5, 6])
        np.testing.assert_array_equal(f["episodes/length"][...], [5, 1, 7])


def test_spilled_zeros_travel_as_a_shape(tmp_path: Path) -> None:
    from gevrm_cli.data.ingest.common import Block, Piece

    folder = tmp_path / "spill"
    folder.mkdir()
    blk = Block([Piece({"a": np.zeros((5, 2))}, {"z": np.zeros((5, 4, 4, 3), np.uint8)})])
    transfer.spill(blk, str(folder))
    assert blk.pieces[0].cameras["z"] == transfer.Zeros((5, 4, 4, 3))
    held = transfer.unspill(blk)
    assert held.paths == [] and held.slots == set()
    z = blk.pieces[0].cameras["z"]
    assert z.shape == (5, 4, 4, 3) and not z.any()
    assert all_zero(np.zeros((3, 2), np.uint8)) and not all_zero(np.eye(3, dtype=np.uint8))
    assert all_zero(np.zeros((0, 2), np.uint8))


def test_imdecode_rgb_matches_bgr_then_cvtcolor() -> None:
    import cv2

    from gevrm_cli.data.codecs import decode_image, encode_image, imdecode_rgb

    img = np.random.default_rng(3).integers(0, 255, (24, 17, 3), dtype=np.uint8)
    for codec in ("jpeg", "png"):
        buf = encode_image(img, codec)
        ref = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(imdecode_rgb(buf), ref)
    np.testing.assert_array_equal(decode_image(encode_image(img, "png")), img)  # lossless: exact
    assert imdecode_rgb(np.frombuffer(b"not an image", np.uint8)) is None
    with pytest.raises(ValueError, match="corrupt"):
        decode_image(np.frombuffer(b"not an image", np.uint8))


def test_statistics_fall_back_to_h5py_when_the_file_cannot_be_mapped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = _frames(21, seed=5)

    def write(name: str) -> dict:
        w = DatasetWriter(tmp_path / name, source_format="teleop", fps=5, codec="lz4")
        w.add_episode({"actions": np.zeros((21, 7), np.float32)}, {"cam": data})
        w.finalize()
        with h5py.File(tmp_path / name, "r") as f:
            return json.loads(f.attrs["stats"])["cameras/cam"]

    direct = write("a.h5")

    def no_mmap(self: FileMap) -> np.ndarray:
        raise OSError("mmap not supported")

    monkeypatch.setattr(FileMap, "array", property(no_mmap))
    assert write("b.h5") == direct
    np.testing.assert_allclose(direct["mean"], data.reshape(-1, 3).mean(0) / 255.0, atol=0.02)


def _read_item(i: int, delay: float = 0.0) -> Block:
    time.sleep(delay)  # workers that outrun the writer find every slot taken (and use files)
    n = 3 + i % 5 if i < 12 else 40  # item 12 is larger than the test's slots
    rng = np.random.default_rng(i)
    cam = rng.integers(1, 255, (n, 8, 8, 3), dtype=np.uint8)
    return Block([Piece({"a": np.full((n, 2), i, np.float32)}, {"cam": cam, "z": np.zeros_like(cam)})])


def test_worker_cameras_travel_in_reused_arena_slots(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transfer, "_SPILL_MIN_BYTES", 0)  # inherited by the forked workers
    folder = tmp_path / "spill"
    folder.mkdir()
    used: list[int] = []
    arena = None
    read = functools.partial(_read_item, delay=0.05)
    for i, (blk, held) in enumerate(transfer.blocks(list(range(13)), read, 2, folder, slot_bytes=4096)):
        assert isinstance(blk, Block)
        ref = _read_item(i).pieces[0]
        np.testing.assert_array_equal(blk.pieces[0].cameras["cam"], ref.cameras["cam"])
        np.testing.assert_array_equal(blk.pieces[0].frames["a"], ref.frames["a"])
        assert not blk.pieces[0].cameras["z"].any() and blk.pieces[0].cameras["z"].strides[0] == 0
        with pytest.raises(ValueError):
            blk.pieces[0].cameras["cam"][0, 0, 0, 0] = 0  # the writer's view is read-only
        if i == 12:  # 40 frames (7680 bytes) do not fit a 4096-byte slot: a file instead
            assert held.slots == set() and any(p.endswith(tuple("0123456789")) for p in held.paths)
        else:
            used.extend(held.slots)
        arena, paths = held.arena, list(held.paths)
        held.release()
        assert all(not Path(p).exists() for p in paths)
    assert arena is not None and arena.slots == 6  # two per worker and two for the writer
    assert len(used) >= 10 and len(set(used)) < len(used)  # slots came back and were reused
    assert arena.n_free() == arena.slots


def test_a_worker_without_a_free_slot_spills_to_a_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(transfer, "_SPILL_MIN_BYTES", 0)
    arena = transfer.Arena(1, 1 << 16)
    taken = arena.take()
    assert taken == 0 and arena.take() is None
    blk = transfer.spill(_read_item(1), str(tmp_path), arena)
    assert isinstance(blk.pieces[0].cameras["cam"], transfer.Spilled)
    assert isinstance(blk.pieces[0].cameras["z"], transfer.Zeros)
    arena.free(taken)
    blk = transfer.spill(_read_item(1), str(tmp_path), arena)
    assert blk.pieces[0].cameras["cam"] == transfer.InSlot(0, 0, (4, 8, 8, 3))
    held = transfer.unspill(blk, arena)
    assert held.slots == {0} and arena.n_free() == 0
    np.testing.assert_array_equal(blk.pieces[0].cameras["cam"], _read_item(1).pieces[0].cameras["cam"])
    held.release()
    assert arena.n_free() == 1


def test_writer_holds_frame_rows_and_camera_room_until_a_commit(tmp_path: Path) -> None:
    w = DatasetWriter(tmp_path / "r.h5", source_format="test", fps=10, compress_threads=2)
    data = _frames(30)
    w.begin_episode("e0")
    for a, b in itertools.pairwise([0, 3, 10, 11]):
        w.append({"x": np.arange(a, b, dtype=np.float32)[:, None]}, {"cam": data[a:b]})
    assert w.f["frames/x"].shape[0] == 0  # rows wait for the commit
    assert w.f["cameras/cam"].shape[0] >= 11  # room allocated ahead, not per append
    w.flush_rows()
    np.testing.assert_array_equal(w.f["frames/x"][:, 0], np.arange(11))
    w.append({"x": np.arange(11, 30, dtype=np.float32)[:, None]}, {"cam": data[11:30]})
    w.end_episode()
    w.commit({"next_item": 1})
    assert w.f["frames/x"].shape[0] == w.f["cameras/cam"].shape[0] == 30  # trimmed to the rows
    w.finalize()
    with h5py.File(tmp_path / "r.h5", "r") as f:
        np.testing.assert_array_equal(f["cameras/cam"][...], data)
        np.testing.assert_array_equal(f["frames/x"][:, 0], np.arange(30))


def test_without_room_for_an_arena_blocks_travel_in_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_room(*args: object) -> None:
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(transfer, "_SPILL_MIN_BYTES", 0)
    monkeypatch.setattr(transfer, "Arena", no_room)
    folder = tmp_path / "spill"
    folder.mkdir()
    for i, (blk, held) in enumerate(transfer.blocks([0, 1, 2], _read_item, 2, folder)):
        assert isinstance(blk, Block) and held.arena is None and held.slots == set() and held.paths
        np.testing.assert_array_equal(blk.pieces[0].cameras["cam"], _read_item(i).pieces[0].cameras["cam"])
        held.release()
