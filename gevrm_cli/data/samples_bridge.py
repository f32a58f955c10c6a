"""Small format-faithful Bridge, teleop and LeRobot sample datasets made in code (tests, demos).

* ``make_bridge_raw``: the WidowX collection layout (bridge_policy.md A.1): dated folders,
  ``raw/traj_group0/traj<N>/images<k>/im_<t>.jpg`` (T+1 JPEGs written by OpenCV), pickled
  ``obs_dict.pkl`` / ``policy_out.pkl`` / ``agent_data.pkl``, and ``lang.txt`` with paraphrases and
  a ``confidence`` line (one trajectory has none).
* ``make_bridge_numpy``: ``bridgedata_raw_to_numpy.py`` output, ``.../train/out.npy``.
* ``make_bridge_rlds``: a ``bridge_dataset/1.0.0`` TFDS folder whose shards are real TFRecord
  framing (masked CRC-32C) around hand-encoded ``tf.train.Example`` protobufs, the feature names
  of ``kpertsch/bridge_rlds_builder`` (A.3), JPEG images, all-zero dummy cameras.
* ``make_teleop``: the generic teleop layout of datasets/teleop.md (UR5-like).
* ``make_lerobot``: a LeRobotDataset v2.1 or v3.0 folder (parquet + mp4).
"""

from __future__ import annotations

import json
import pickle
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.data.samples import synthetic_frames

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


def make_bridge_numpy(
    root: str | Path,
    lengths: tuple[int, ...] = (6, 4, 7),
    cameras: int = 2,
    size: int = 32,
    task: str = "drawer_pnp",
    seed: int = 0,
) -> Path:
    """Write ``bridgedata_raw_to_numpy.py`` output: ``<root>/.../<task>/01/train/out.npy``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    out = root / "bridge_data_v2" / "datacol2_toykitchen7" / task / "01" / "train"
    out.mkdir(parents=True, exist_ok=True)
    trajs = []
    for i, t_act in enumerate(lengths):
        state, acts = bridge_trajectory(t_act, rng)
        imgs = {
            f"images{c}": synthetic_frames(t_act + 1, size, size, rng, phase=i + c) for c in range(cameras)
        }
        steps = [
            {**{k: v[j] for k, v in imgs.items()}, "state": state[j], "time_stamp": float(j)}
            for j in range(t_act + 1)
        ]
        trajs.append(
            {
                "observations": steps[:-1],
                "next_observations": steps[1:],
                "actions": [a for a in acts],
                "terminals": [0] * t_act,
                "language": [f"open the drawer {i}"] if i != 1 else [""],
            }
        )
    arr = np.empty(len(trajs), dtype=object)
    arr[:] = trajs
    np.save(out / "out.npy", arr, allow_pickle=True)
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
    from gevrm_cli.data.ingest.rlds import masked_crc32c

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


# ----------------------------------------------------------------------------------- teleop
def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """An mp4 (OpenCV's mp4v encoder) of RGB uint8 (T, H, W, 3) frames."""
    _t, h, w, _ = frames.shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
    return Path(path)


def make_teleop(
    root: str | Path,
    lengths: tuple[int, ...] = (6, 9, 5),
    size: tuple[int, int] = (48, 64),
    fps: float = 5.0,
    seed: int = 0,
) -> Path:
    """A UR5-like teleop dataset (datasets/teleop.md): camera ``front`` as mp4 (trajectories 0, 2)
    or a png folder (1), 7-D relative pose + binary gripper actions (npy, or csv with a header
    for 1), state, instruction.txt (missing for 2), one frame more than actions for 2."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    meta = {
        "fps": fps,
        "robot": "UR5",
        "cameras": ["front"],
        "action": {
            "dim": 7,
            "relative": True,
            "gripper_dim": 6,
            "description": "dx, dy, dz (m), droll, dpitch, dyaw (rad) in the base frame, gripper 1 closed / 0 open",
        },
        "state": {"dim": 7, "description": "x, y, z, roll, pitch, yaw, gripper"},
    }
    (root / "meta.json").write_text(json.dumps(meta, indent=2))
    h, w = size
    for i, t in enumerate(lengths):
        d = root / f"traj_{i:03d}"
        d.mkdir(exist_ok=True)
        frames = synthetic_frames(t, h, w, rng, phase=i)
        if i % 3 == 1:
            (d / "front").mkdir(exist_ok=True)
            for k, f in enumerate(frames):
                cv2.imwrite(str(d / "front" / f"{k}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        else:
            write_video(d / "front.mp4", frames, fps)
        n_act = t - 1 if i % 3 == 2 else t
        acts = np.concatenate(
            [rng.normal(0, 0.01, (n_act, 6)), (np.arange(n_act)[:, None] > n_act // 2).astype(float)], 1
        )
        state = np.cumsum(np.concatenate([rng.normal(0, 0.01, (t, 6)), np.zeros((t, 1))], 1), 0)
        if i % 3 == 1:
            header = "dx,dy,dz,droll,dpitch,dyaw,gripper"
            (d / "actions.csv").write_text(
                header + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in acts) + "\n"
            )
        else:
            np.save(d / "actions.npy", acts)
        np.save(d / "state.npy", state)
        if i % 3 != 2:
            (d / "instruction.txt").write_text(f"pick up the cup {i}\n")
    return root


# ----------------------------------------------------------------------------------- LeRobot
def make_lerobot(
    root: str | Path,
    version: str = "v3.0",
    lengths: tuple[int, ...] = (6, 8, 5),
    size: tuple[int, int] = (32, 48),
    fps: int = 10,
    seed: int = 0,
) -> Path:
    """A LeRobotDataset folder (ecosystem.md §1.3): meta/info.json, tasks, episodes, parquet
    data and one mp4 per camera (v3.0: many episodes per file; v2.1: one file per episode)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    rng = np.random.default_rng(seed)
    h, w = size
    tasks = ["pick up the cube", "push the cube left"]
    features: dict[str, Any] = {
        "action": {"dtype": "float32", "shape": [6], "names": [f"a{i}" for i in range(6)]},
        "observation.state": {"dtype": "float32", "shape": [6], "names": [f"s{i}" for i in range(6)]},
        "observation.images.top": {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "mp4v",
                "video.pix_fmt": "yuv420p",
                "video.fps": fps,
                "video.channels": 3,
            },
        },
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    eps = []
    index = 0
    for e, t in enumerate(lengths):
        eps.append(
            {
                "episode_index": e,
                "task_index": e % 2,
                "length": t,
                "action": rng.normal(size=(t, 6)).astype(np.float32),
                "state": rng.normal(size=(t, 6)).astype(np.float32),
                "frames": synthetic_frames(t, h, w, rng, phase=e),
                "index0": index,
            }
        )
        index += t

    def table(ep_list: list[dict[str, Any]]) -> Any:
        cols: dict[str, list[Any]] = {
            k: []
            for k in (
                "action",
                "observation.state",
                "timestamp",
                "frame_index",
                "episode_index",
                "index",
                "task_index",
            )
        }
        for ep in ep_list:
            for j in range(ep["length"]):
                cols["action"].append(ep["action"][j].tolist())
                cols["observation.state"].append(ep["state"][j].tolist())
                cols["timestamp"].append(j / fps)
                cols["frame_index"].append(j)
                cols["episode_index"].append(ep["episode_index"])
                cols["index"].append(ep["index0"] + j)
                cols["task_index"].append(ep["task_index"])
        return pa.table(
            {
                "action": pa.array(cols["action"], pa.list_(pa.float32(), 6)),
                "observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32(), 6)),
                "timestamp": pa.array(cols["timestamp"], pa.float32()),
                "frame_index": pa.array(cols["frame_index"], pa.int64()),
                "episode_index": pa.array(cols["episode_index"], pa.int64()),
                "index": pa.array(cols["index"], pa.int64()),
                "task_index": pa.array(cols["task_index"], pa.int64()),
            }
        )

    (root / "meta").mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {
        "codebase_version": version,
        "robot_type": "so100",
        "fps": fps,
        "features": features,
        "total_episodes": len(eps),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "splits": {"train": f"0:{len(eps)}"},
    }
    if version.startswith("v2"):
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        with open(root / "meta" / "tasks.jsonl", "w") as f:
            for i, task in enumerate(tasks):
                f.write(json.dumps({"task_index": i, "task": task}) + "\n")
        with open(root / "meta" / "episodes.jsonl", "w") as f:
            for ep in eps:
                f.write(
                    json.dumps(
                        {
                            "episode_index": ep["episode_index"],
                            "tasks": [tasks[ep["task_index"]]],
                            "length": ep["length"],
                        }
                    )
                    + "\n"
                )
        for ep in eps:
            p = root / info["data_path"].format(episode_chunk=0, episode_index=ep["episode_index"])
            p.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table([ep]), p)
            v = root / info["video_path"].format(
                episode_chunk=0, video_key="observation.images.top", episode_index=ep["episode_index"]
            )
            v.parent.mkdir(parents=True, exist_ok=True)
            write_video(v, ep["frames"], fps)
    else:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        pq.write_table(
            pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": tasks}),
            root / "meta" / "tasks.parquet",
        )
        d = root / info["data_path"].format(chunk_index=0, file_index=0)
        d.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table(eps), d)
        v = root / info["video_path"].format(video_key="observation.images.top", chunk_index=0, file_index=0)
        v.parent.mkdir(parents=True, exist_ok=True)
        write_video(v, np.concatenate([ep["frames"] for ep in eps]), fps)
        rows: dict[str, list[Any]] = {
            k: []
            for k in (
                "episode_index",
                "tasks",
                "length",
                "data/chunk_index",
                "data/file_index",
                "dataset_from_index",
                "dataset_to_index",
            )
        }
        vk = "videos/observation.images.top/"
        for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            rows[vk + k] = []
        for ep in eps:
            rows["episode_index"].append(ep["episode_index"])
            rows["tasks"].append([tasks[ep["task_index"]]])
            rows["length"].append(ep["length"])
            rows["data/chunk_index"].append(0)
            rows["data/file_index"].append(0)
            rows["dataset_from_index"].append(ep["index0"])
            rows["dataset_to_index"].append(ep["index0"] + ep["length"])
            rows[vk + "chunk_index"].append(0)
            rows[vk + "file_index"].append(0)
            rows[vk + "from_timestamp"].append(ep["index0"] / fps)
            rows[vk + "to_timestamp"].append((ep["index0"] + ep["length"]) / fps)
        e = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        e.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(rows), e)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return root
