"""Format-faithful Bridge sample datasets made in code, for tests and bench/bench_ingest_bridge.py.

* ``make_bridge_raw``: the WidowX collection layout (docs/bridge_policy.md §1.1): dated folders,
  ``raw/traj_group0/traj<N>/images<k>/im_<t>.jpg`` (T+1 JPEGs written by OpenCV), pickled
  ``obs_dict.pkl`` / ``policy_out.pkl`` / ``agent_data.pkl``, and ``lang.txt`` with paraphrases and
  a ``confidence`` line (one trajectory has none).
* ``make_bridge_rlds``: a ``bridge_dataset/1.0.0`` TFDS folder whose shards are real TFRecord
  framing (masked CRC-32C) around hand-encoded ``tf.train.Example`` protobufs, the feature names
  of ``kpertsch/bridge_rlds_builder`` (A.3), JPEG images, all-zero dummy cameras.

The numpy layout, teleop and LeRobot samples, which no benchmark uses, live in tests/data/samples.py.
"""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.testing.calvin import synthetic_frames

# ----------------------------------------------------------------------------------- Bridge


def bridge_trajectory(t_actions: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(full_state (T+1, 7), commanded actions (T, 7)) with a gripper that closes through
    intermediate values and ends on one (exercises every binarisation branch)."""
    t = np.arange(t_actions + 1)[:, None]
    xyz = np.concatenate([0.3 + 0.01 * t, 0.02 * np.sin(t * 0.3), 0.1 + 0.005 * t], 1)
    rpy = np.concatenate([0.05 * np.sin(t * 0.2), 0.03 * np.cos(t * 0.2), np.pi - 0.02 * t], 1)
    grip_state = np.clip(1.0 - t / max(1, t_actions), 0, 1)
    state = np.concatenate([xyz, rpy, grip_state], 1) + rng.normal(0, 1e-4, (t_actions + 1, 7))
    g = np.ones(t_actions)
    k = t_actions // 3
    for j, v in enumerate((0.6, 0.3)):
        if k + j < t_actions:
            g[k + j] = v
    g[k + 2 :] = 0.0
    if t_actions >= 4:
        g[-1] = 0.5  # trailing in-between value: keeps the raw value
    acts = np.concatenate(
        [np.diff(state[:, :6], axis=0) + rng.normal(0, 1e-3, (t_actions, 6)), g[:, None]], 1
    )
    return state, np.clip(acts, [-0.05] * 3 + [-0.25] * 3 + [0], [0.05] * 3 + [0.25] * 3 + [1])


def make_bridge_raw(
    root: str | Path,
    lengths: tuple[int, ...] = (6, 9, 5),
    cameras: int = 2,
    size: tuple[int, int] = (48, 64),
    date: str = "2023-04-19_09-18-15",
    task: str = "drawer_pnp",
    seed: int = 0,
) -> Path:
    """Write raw trajectories; ``lengths`` are action counts T (each has T+1 frames). Returns
    the collection root (``root``); trajectory i lives under ``.../raw/traj_group0/traj<i>``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    dated = root / "bridge_data_v2" / "datacol2_toykitchen7" / task / "01" / date
    dated.mkdir(parents=True, exist_ok=True)
    (dated / "collection_metadata.json").write_text(json.dumps({"camera_type": "C920"}))
    (dated / "config.json").write_text("{}")
    h, w = size
    for i, t_act in enumerate(lengths):
        traj = dated / "raw" / "traj_group0" / f"traj{i}"
        state, acts = bridge_trajectory(t_act, rng)
        for c in range(cameras):
            d = traj / f"images{c}"
            d.mkdir(parents=True, exist_ok=True)
            for k, img in enumerate(synthetic_frames(t_act + 1, h, w, rng, phase=i + c)):
                cv2.imwrite(
                    str(d / f"im_{k}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
                )  # RGB→BGR as the robot stack does
        obs = {
            "full_state": state,
            "state": state.copy(),
            "qpos": rng.normal(0, 0.3, (t_act + 1, 6)),
            "qvel": np.zeros((t_act + 1, 6)),
            "desired_state": state + 0.001,
            "eef_transform": np.tile(np.eye(4), (t_act + 1, 1, 1)),
            "time_stamp": [float(1.68e9 + 0.2 * k) for k in range(t_act + 1)],
            "high_bound": np.array([0.5, 0.2, 0.3, 1.5, 1.5]),
            "low_bound": np.array([0.1, -0.2, 0.0, -1.5, -1.5]),
        }
        pol = [
            {
                "actions": acts[k],
                "new_robot_transform": np.eye(4),
                "delta_robot_transform": np.eye(4),
                "policy_type": "VRTeleopPolicy",
            }
            for k in range(t_act)
        ]
        (traj / "obs_dict.pkl").write_bytes(pickle.dumps(obs))
        (traj / "policy_out.pkl").write_bytes(pickle.dumps(pol))
        (traj / "agent_data.pkl").write_bytes(pickle.dumps({"traj_ok": True, "term_t": t_act}))
        if i % 3 == 0:
            (traj / "lang.txt").write_text(f"open the drawer {i}\nconfidence: 1\npull the drawer open {i}\n")
        elif i % 3 == 2:
            (traj / "lang.txt").write_text(f"put the pot in the drawer {i}\n")
    return root


# ------------------------------------------------------------- protobuf + TFRecord encoding
def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def encode_feature(kind: str, values: Any, packed: bool = True) -> bytes:
    """tf.train.Feature bytes: kind 'bytes' | 'float' | 'int64'."""
    if kind == "bytes":
        return _len_field(1, b"".join(_len_field(1, bytes(v)) for v in values))
    if kind == "float":
        arr = np.asarray(values, "<f4").reshape(-1)
        inner = (
            _len_field(1, arr.tobytes())
            if packed
            else b"".join(_varint(1 << 3 | 5) + struct.pack("<f", v) for v in arr)
        )
        return _len_field(2, inner)
    ints = [int(v) for v in np.asarray(values).reshape(-1)]
    inner = (
        _len_field(1, b"".join(_varint(v) for v in ints))
        if packed
        else b"".join(_varint(1 << 3 | 0) + _varint(v) for v in ints)
    )
    return _len_field(3, inner)


def _encode_features(feats: dict[str, tuple[str, Any]], packed: bool) -> bytes:
    return b"".join(
        _len_field(1, _len_field(1, k.encode()) + _len_field(2, encode_feature(kind, v, packed)))
        for k, (kind, v) in feats.items()
    )


def encode_example(feats: dict[str, tuple[str, Any]], packed: bool = True) -> bytes:
    """A serialized tf.train.Example from ``{key: (kind, values)}``."""
    return _len_field(1, _encode_features(feats, packed))


def encode_sequence_example(
    context: dict[str, tuple[str, Any]], lists: dict[str, tuple[str, list[Any]]], packed: bool = True
) -> bytes:
    """A serialized tf.train.SequenceExample; ``lists`` values are per-step value lists."""
    fl = b"".join(
        _len_field(
            1,
            _len_field(1, k.encode())
            + _len_field(2, b"".join(_len_field(1, encode_feature(kind, step, packed)) for step in steps)),
        )
        for k, (kind, steps) in lists.items()
    )
    return _len_field(1, _encode_features(context, packed)) + _len_field(2, fl)


def write_tfrecord(path: str | Path, records: list[bytes]) -> Path:
    from gevrm_cli.data.ingest.tfrecord import masked_crc32c

    with open(path, "wb") as f:
        for data in records:
            head = struct.pack("<Q", len(data))
            f.write(
                head + struct.pack("<I", masked_crc32c(head)) + data + struct.pack("<I", masked_crc32c(data))
            )
    return Path(path)


def _jpeg(img: np.ndarray) -> bytes:
    _ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return buf.tobytes()


def bridge_rlds_episode(
    t: int, rng: np.random.Generator, index: int, size: int = 32, instruction: str = "open the drawer"
) -> dict[str, tuple[str, Any]]:
    """The flattened TFDS features of one ``bridge_dataset`` episode with T steps."""
    state, acts = bridge_trajectory(t, rng)
    state = state[:t]  # the final frame is not stored in RLDS
    feats: dict[str, tuple[str, Any]] = {}
    for c in range(4):
        frames = (
            synthetic_frames(t, size, size, rng, phase=index + c)
            if c < 2
            else np.zeros((t, size, size, 3), np.uint8)
        )
        feats[f"steps/observation/image_{c}"] = ("bytes", [_jpeg(f) for f in frames])
    feats["steps/observation/state"] = ("float", state.astype(np.float32))
    feats["steps/action"] = ("float", acts.astype(np.float32))
    feats["steps/discount"] = ("float", np.ones(t))
    feats["steps/reward"] = ("float", np.r_[np.zeros(t - 1), 1.0])
    feats["steps/is_first"] = ("int64", np.r_[1, np.zeros(t - 1)])
    feats["steps/is_last"] = ("int64", np.r_[np.zeros(t - 1), 1])
    feats["steps/is_terminal"] = ("int64", np.r_[np.zeros(t - 1), 1])
    feats["steps/language_instruction"] = ("bytes", [instruction.encode()] * t)
    feats["steps/language_embedding"] = (
        "float",
        np.zeros((t, 512)) if not instruction else rng.normal(size=(t, 512)),
    )
    feats["episode_metadata/file_path"] = (
        "bytes",
        [
            f"/data/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/2023-04-19_09-18-15/raw/traj_group0/traj{index}".encode()
        ],
    )
    feats["episode_metadata/episode_id"] = ("int64", [index])
    for c in range(4):
        feats[f"episode_metadata/has_image_{c}"] = ("int64", [0])  # the builder bug: always False
    feats["episode_metadata/has_language"] = ("int64", [int(bool(instruction))])
    return feats


def make_bridge_rlds(
    root: str | Path,
    train: tuple[tuple[int, ...], ...] = ((5, 7), (4,)),
    val: tuple[tuple[int, ...], ...] = ((6,),),
    size: int = 32,
    packed: bool = True,
    seed: int = 0,
) -> Path:
    """Write ``<root>/bridge_dataset/1.0.0`` with one shard per tuple of episode lengths."""
    d = Path(root) / "bridge_dataset" / "1.0.0"
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    index = 0
    splits = []
    for split, shards in (("train", train), ("val", val)):
        lens = []
        for s, lengths in enumerate(shards):
            recs = []
            for t in lengths:
                instr = "" if index == 1 else f"open the drawer {index}"
                recs.append(encode_example(bridge_rlds_episode(t, rng, index, size, instr), packed=packed))
                index += 1
            write_tfrecord(d / f"bridge_dataset-{split}.tfrecord-{s:05d}-of-{len(shards):05d}", recs)
            lens.append(str(len(lengths)))
        splits.append(
            {
                "name": split,
                "numBytes": "0",
                "shardLengths": lens,
                "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            }
        )
    (d / "dataset_info.json").write_text(
        json.dumps({"name": "bridge_dataset", "version": "1.0.0", "fileFormat": "tfrecord", "splits": splits})
    )
    (d / "features.json").write_text(
        json.dumps({"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict"})
    )
    return d
