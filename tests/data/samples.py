"""Small format-faithful sample datasets made in code for the ingest tests (no benchmark needs them).

* ``make_bridge_numpy``: ``bridgedata_raw_to_numpy.py`` output, ``.../train/out.npy``.
* ``make_teleop``: the generic teleop layout of datasets/teleop.md (UR5-like).
* ``make_lerobot``: a LeRobotDataset v2.1 or v3.0 folder (parquet + mp4).

The raw and RLDS Bridge samples are in gevrm_cli/testing/bridge.py (bench/bench_ingest_bridge.py uses them).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.testing.bridge import bridge_trajectory
from gevrm_cli.testing.calvin import synthetic_frames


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
