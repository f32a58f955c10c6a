"""RLDS ``bridge_dataset`` shards read without TensorFlow: CRC-32C, TFRecord framing, the protobuf
wire decoder, the Bridge feature mapping, corrupt/truncated shards and resume after a kill."""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge
from gevrm_cli.data.ingest.tfrecord import (
    crc32c,
    crc32c_numpy,
    masked_crc32c,
    parse_example,
    read_record,
    scan_tfrecord,
)
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.testing.bridge import (
    bridge_rlds_episode,
    encode_example,
    encode_sequence_example,
    make_bridge_rlds,
    write_tfrecord,
)
from tests.data.ingest_helpers import assert_same_h5, h5_contents, kill_mid_run


def _bitwise_crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
    return crc ^ 0xFFFFFFFF


@pytest.mark.parametrize("crc32c", [crc32c, crc32c_numpy], ids=["default", "numpy"])
def test_crc32c_check_values(crc32c: Callable[[bytes], int]) -> None:
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C catalogue check value
    assert crc32c(b"") == 0
    assert crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4: 32 bytes of zeros
    assert crc32c(bytes(range(32))) == 0x46DD794E  # RFC 3720 B.4: incrementing bytes
    rng = np.random.default_rng(0)
    for n in (1, 1023, 16 * 1024, 16 * 1024 + 1, 70_001):  # both code paths and the row boundary
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == _bitwise_crc32c(data), n
    c = crc32c(b"abc")
    assert masked_crc32c(b"abc") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_protobuf_packed_unpacked_and_sequence_example() -> None:
    feats = {
        "b": ("bytes", [b"x", b"", b"\x00\xff"]),
        "f": ("float", np.array([1.5, -2.25, 3e-8], np.float32)),
        "i": ("int64", [0, 1, -1, 2**40, -(2**62)]),
    }
    for packed in (True, False):
        got, steps = parse_example(encode_example(feats, packed=packed))
        assert steps is None
        assert got["b"].kind == "bytes" and got["b"].value == [b"x", b"", b"\x00\xff"]
        np.testing.assert_array_equal(got["f"].value, feats["f"][1])
        assert got["i"].value.tolist() == [0, 1, -1, 2**40, -(2**62)]
    seq = encode_sequence_example({"ctx": ("int64", [7])}, {"steps/x": ("float", [[1, 2], [3, 4], [5, 6]])})
    got, steps = parse_example(seq)
    assert steps == 3 and got["ctx"].value.tolist() == [7]
    assert got["steps/x"].value.tolist() == [1, 2, 3, 4, 5, 6]
    with pytest.raises(ValueError, match=r"not a tf\.train\.Example"):
        parse_example(b"\x0a\xff\x01garbage")


def test_rlds_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    eps = [
        bridge_rlds_episode(t, rng, i, size=24, instruction=f"task {i}" if i != 1 else "")
        for i, t in enumerate((5, 7, 4))
    ]
    shard = tmp_path / "ds" / "bridge_dataset-train.tfrecord-00000-of-00001"
    shard.parent.mkdir()
    write_tfrecord(
        shard, [encode_example(eps[0]), encode_example(eps[1], packed=False), encode_example(eps[2])]
    )
    out = tmp_path / "rlds.h5"
    s = ingest_bridge(shard.parent, BridgeOptions(out=out))
    assert s.source_format == "bridge-rlds"
    assert (
        s.extra["empty_instructions"] == 1 and s.extra["dummy_images2"] == 3 and s.extra["dummy_images3"] == 3
    )
    with open_dataset(out) as ds:
        assert ds.episode_lengths.tolist() == [5, 7, 4]  # T steps, the final frame is not stored
        assert ds.cameras == ["images0", "images1", "images2", "images3"]
        for e, f in enumerate(eps):
            a, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            for c in range(4):
                src = np.stack(
                    [
                        cv2.cvtColor(
                            cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
                        )
                        for b in f[f"steps/observation/image_{c}"][1]
                    ]
                )
                np.testing.assert_array_equal(ds.read_frames(f"images{c}", a, a + n), src)
            state = f["steps/observation/state"][1].reshape(n, 7)
            action = f["steps/action"][1].reshape(n, 7)
            np.testing.assert_array_equal(ds.read("state", a, a + n), state)
            np.testing.assert_array_equal(ds.read("raw_actions", a, a + n), action)
            acts = ds.read("actions", a, a + n)
            # Octo's bridge_dataset_transform on the first T-1 steps; the last row holds
            np.testing.assert_allclose(acts[:-1, :6], state[1:, :6] - state[:-1, :6], atol=1e-7)
            assert set(np.unique(acts[:-1, 6])) <= {0.0, 1.0} | {float(action[-1, 6])}
            assert (acts[-1, :6] == 0).all()
        assert ds.lang.ann == ["task 0", "", "task 2"] and ds.lang.task == ["drawer_pnp"] * 3


def test_splits_and_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_bridge_rlds(tmp_path / "tfds")
    assert run(["ingest", "bridge", str(root), "--out", str(tmp_path / "all.h5"), "--json"]) == 0
    with open_dataset(tmp_path / "all.h5") as ds:
        assert ds.n_episodes == 4
    s = ingest_bridge(root, BridgeOptions(out=tmp_path / "val.h5", split="val", cameras=("image_0",)))
    assert s.episodes == 1 and list(s.cameras) == ["images0"]
    s = ingest_bridge(root, BridgeOptions(out=tmp_path / "tr.h5", split="train"))
    assert s.episodes == 3


def test_corrupt_and_truncated_shards(tmp_path: Path) -> None:
    root = make_bridge_rlds(tmp_path / "tfds", train=((5, 6, 4),), val=())
    shard = next(root.glob("*train*"))
    recs = scan_tfrecord(shard)
    assert len(recs) == 3
    data = bytearray(shard.read_bytes())
    # flip one byte inside record 1's data: its data CRC fails, naming file and offset
    off1, len1 = recs[1]
    data[off1 + 12 + len1 // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetFormatError, match=f"corrupt TFRecord record at byte offset {off1}") as ei:
        read_record(shard, *recs[1])
    assert ei.value.path == str(shard)
    with pytest.raises(DatasetFormatError, match=f"byte offset {off1}"):
        ingest_bridge(root, BridgeOptions(out=tmp_path / "c.h5"))
    s = ingest_bridge(root, BridgeOptions(out=tmp_path / "c.h5", skip_bad=True))
    assert s.episodes == 2 and len(s.skipped) == 1
    # truncate inside the last record: the framing scan reports it
    off2, _ = recs[2]
    shard.write_bytes(bytes(data[: off2 + 30]))
    with pytest.raises(DatasetFormatError, match=f"truncated TFRecord record at byte offset {off2}"):
        ingest_bridge(root, BridgeOptions(out=tmp_path / "t.h5"))
    # a length header whose CRC does not match: not a TFRecord
    bad = root / "bridge_dataset-train.tfrecord-00000-of-00001"
    bad.write_bytes(struct.pack("<Q", 5) + b"\0\0\0\0" + b"hello" + b"\0\0\0\0")
    with pytest.raises(DatasetFormatError, match="corrupt TFRecord length header at byte offset 0"):
        scan_tfrecord(bad)


def test_rlds_resume_after_kill(tmp_path: Path) -> None:
    root = make_bridge_rlds(tmp_path / "tfds", train=((3, 4, 3), (5, 3)), val=((4,),), size=16)
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    ingest_bridge(root, BridgeOptions(out=ref))
    code = f"from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge; ingest_bridge({str(root)!r}, BridgeOptions(out={str(out)!r}))"
    kill_mid_run(code, out)
    s = ingest_bridge(root, BridgeOptions(out=out, resume=True))
    assert s.resumed_from_item >= 2 and s.episodes == 6
    assert_same_h5(ref, out)


def test_sequence_example_equals_example(tmp_path: Path) -> None:
    """The same episode as a flat Example (TFDS) and as a SequenceExample gives the same file."""
    rng = np.random.default_rng(3)
    f = bridge_rlds_episode(4, rng, 0, size=16)
    ctx = {k: v for k, v in f.items() if not k.startswith("steps/")}
    lists = {}
    for k, (kind, v) in f.items():
        if k.startswith("steps/"):
            vals = list(v) if kind == "bytes" else np.asarray(v).reshape(4, -1)
            lists[k] = (kind, [[x] if kind == "bytes" else x for x in vals])
    for name, rec in (("ex", encode_example(f)), ("seq", encode_sequence_example(ctx, lists))):
        (tmp_path / name).mkdir()
        write_tfrecord(tmp_path / name / "bridge_dataset-train.tfrecord-00000-of-00001", [rec])
        ingest_bridge(tmp_path / name, BridgeOptions(out=tmp_path / f"{name}.h5"))
    a, b = h5_contents(tmp_path / "ex.h5"), h5_contents(tmp_path / "seq.h5")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if k != "attrs")


def test_workers_hand_frames_over_in_files_and_read_each_record_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With workers every camera array goes through a mapped file (threshold lowered so these
    small frames take that path); the result equals the one-process ingest, the transfer folder is
    gone afterwards, all-zero dummy cameras are recorded in the stats without being read, and the
    camera-size check reads no record twice."""
    from gevrm_cli.data.ingest import rlds, transfer

    root = make_bridge_rlds(tmp_path / "tfds", train=((3, 4, 3), (5, 3)), val=(), size=16)
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    calls: list[tuple[str, int]] = []
    real = rlds.read_rlds_record

    def counting(item: tuple[str, int, int, int], opts: BridgeOptions) -> object:
        calls.append((item[0], item[1]))
        return real(item, opts)

    decodes: list[str] = []
    real_decode = rlds.decode_jpeg_bytes

    def counting_decode(data: bytes, source: str) -> np.ndarray:
        decodes.append(str(source))
        return real_decode(data, source)

    monkeypatch.setattr(rlds, "read_rlds_record", counting)
    monkeypatch.setattr(rlds, "decode_jpeg_bytes", counting_decode)
    s = ingest_bridge(root, BridgeOptions(out=ref))
    assert s.episodes == 5 and len(calls) == len(set(calls)) == 5
    # The two dummy cameras repeat one black JPEG per episode: decoded once each, not per step.
    steps = 3 + 4 + 3 + 5 + 3
    assert sum(" images2 " in d for d in decodes) == sum(" images3 " in d for d in decodes) == 5
    assert 5 <= sum(" images0 " in d for d in decodes) <= steps  # real frames repeat only by chance
    monkeypatch.setattr(transfer, "_SPILL_MIN_BYTES", 0)
    ingest_bridge(root, BridgeOptions(out=out, workers=2))
    assert_same_h5(ref, out)
    assert not transfer.spill_dir(out).exists()
    # One arena slot, shared by blocks whose whole chunks the writer's threads compress straight
    # from it; the rest through files. (Whether the writer waits for those threads before freeing
    # the slot is a race no test here pins down: run_ingest calls wait_chunks() first.)
    real_arena = transfer.Arena
    root = make_bridge_rlds(tmp_path / "long", train=((9, 10), (11, 9)), val=(), size=16)  # whole chunks
    ingest_bridge(root, BridgeOptions(out=ref, overwrite=True))
    monkeypatch.setattr(transfer, "Arena", lambda slots, size, ctx: real_arena(1, size, ctx))
    ingest_bridge(root, BridgeOptions(out=out, workers=2, overwrite=True))
    assert_same_h5(ref, out)
    with open_dataset(ref) as ds:
        st = ds.stats
        assert st["cameras/images2"]["all_zero"] and st["cameras/images2"]["mean"] == [0.0] * 3
        assert "all_zero" not in st["cameras/images0"] and st["cameras/images0"]["std"][0] > 0
        frames = ds.read_frames("images0", 0, ds.n_frames)
        np.testing.assert_allclose(
            st["cameras/images0"]["mean"], frames.reshape(-1, 3).mean(0) / 255.0, atol=0.03
        )
