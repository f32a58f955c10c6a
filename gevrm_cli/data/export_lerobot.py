"""A gevrm HDF5 dataset → a LeRobotDataset v3.0 folder (layout: docs/ecosystem.md §1).

    export_lerobot("calvin_d.h5", "calvin_d_lerobot", LeRobotExportOptions())

Writes what LeRobot's own writer leaves after ``finalize()``:

    meta/info.json                         codebase_version v3.0, fps, features, counters, path templates
    meta/stats.json                        per feature min/max/mean/std/count/q01/q10/q50/q90/q99
    meta/tasks.parquet                     task_index, indexed by the task string (pandas metadata)
    meta/episodes/chunk-000/file-000.parquet  one row per episode: data/video file indices, frame
                                           ranges, from/to timestamps, flattened stats/<feature>/<stat>
    data/chunk-000/file-000.parquet        frames of many episodes, one row group per episode
    videos/observation.images.<cam>/chunk-000/file-000.mp4   one stream per camera

Mapping: ``actions`` (or ``action_key``) → ``action``, ``state`` (else ``robot_obs``) →
``observation.state``, other per-frame keys keep their name, cameras → ``observation.images.<cam>``.
``timestamp`` is the source's when it has one, else frame/fps; ``frame_index`` counts from 0 in each
episode. Each frame's task is the instruction of the language window covering it (the one that
starts last when windows overlap; ``""`` where none does).

Video: LeRobot encodes AV1 (libsvtav1) through PyAV. OpenCV's bundled FFmpeg here has no AV1 or
H.264 encoder; it offers MPEG-4 Part 2 (``mp4v``, fast) and VP9 (``vp09``, a little sharper but much
slower to encode; figures in bench/README.md §2.11). Both decode with torchcodec/PyAV/OpenCV, so
LeRobot reads either; mp4v is the default. ``lerobot-edit-dataset --operation.type=reencode_videos``
re-encodes to AV1 where PyAV has it.

The folder is written as ``<out>.partial`` and renamed at the end.
"""

# size: the whole v3.0 exporter in one place: layout, stats, the episode writer and meta/*.json
from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.data.stats import sample_rows
from gevrm_cli.errors import ConfigError, DatasetFormatError, require_package
from gevrm_cli.progress import Progress, ensure

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
IMAGE_STATS_FRAMES = 512
VIDEO_CODECS = {"mp4v": "mpeg4", "vp09": "vp9"}  # OpenCV fourcc → FFmpeg codec name in info.json
# Per-frame gevrm keys with no LeRobot column: the source frame id clashes with frame_index on the
# way back in, and the index keys are rebuilt from the episode table.
SKIPPED_KEYS = (S.FRAME_ID, S.EPISODE, S.SCENE_ID, S.TIMESTAMP)


@dataclass
class LeRobotExportOptions:
    out: Path | str = "lerobot_dataset"
    action_key: str = S.ACTIONS
    state_key: str | None = None
    """Default: ``state`` if the file has it, else ``robot_obs``, else no observation.state."""
    cameras: tuple[str, ...] | None = None
    video_codec: str = "mp4v"
    robot_type: str | None = None
    overwrite: bool = False


def video_key(cam: str) -> str:
    return f"observation.images.{cam}"


def _stats(x: np.ndarray, axis: int | tuple[int, ...] = 0, keepdims: bool = False) -> dict[str, list[Any]]:
    """LeRobot's per-feature statistics (compute_stats.get_feature_stats) as JSON lists."""
    x = x.astype(np.float64)
    out = {
        "min": x.min(axis=axis, keepdims=keepdims),
        "max": x.max(axis=axis, keepdims=keepdims),
        "mean": x.mean(axis=axis, keepdims=keepdims),
        "std": x.std(axis=axis, keepdims=keepdims),
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=axis, keepdims=keepdims)
    res: dict[str, list[Any]] = {k: np.asarray(v).tolist() for k, v in out.items()}
    res["count"] = [int(x.shape[0])]
    return res


def _image_stats(frames: np.ndarray) -> dict[str, list[Any]]:
    """(T, H, W, C) uint8 → per-channel stats on [0, 1], shaped (C, 1, 1) as LeRobot stores them."""
    chw = frames.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    s = _stats(chw, axis=(0, 2, 3), keepdims=True)
    return {k: (np.asarray(v)[0].tolist() if k != "count" else v) for k, v in s.items()}


def _column(pa: Any, arr: np.ndarray) -> Any:
    """Scalars as plain columns, vectors as fixed-size lists (datasets.Sequence(length=n))."""
    if arr.ndim == 1:
        return pa.array(arr)
    flat = pa.array(np.ascontiguousarray(arr).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(arr.shape[1:])))


def _tasks_table(pa: Any, tasks: list[str]) -> Any:
    """tasks.parquet as pandas writes LeRobot's DataFrame(task_index, index=Index(tasks, name="task"))."""
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def frame_tasks(ds: GevrmFile, start: int, length: int) -> list[str]:
    """The instruction covering each frame of rows [start, start + length): the window that starts
    last wins where windows overlap, ``""`` where none covers the frame."""
    lang = ds.lang
    out = [""] * length
    best = np.full(length, -1, np.int64)
    for i in range(len(lang)):
        a, b = max(int(lang.start[i]), start), min(int(lang.end[i]), start + length)
        if a >= b:
            continue
        sl = slice(a - start, b - start)
        take = best[sl] < int(lang.start[i])
        idx = np.flatnonzero(take) + (a - start)
        for j in idx:
            out[j] = lang.ann[i]
        best[idx] = int(lang.start[i])
    return out


class _Files:
    """Rolls data/video files over at LeRobot's size limits (update_chunk_file_indices)."""

    def __init__(self, limit_mb: int) -> None:
        self.limit = limit_mb * 2**20
        self.chunk = self.file = 0
        self.bytes = 0
        self.frames = 0

    def room_for(self, nbytes: int) -> bool:
        return self.bytes == 0 or self.bytes + nbytes <= self.limit

    def next(self) -> None:
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0
        self.bytes = self.frames = 0


class _VideoWriter:
    def __init__(self, path: Path, fourcc: str, fps: int, hw: tuple[int, int]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (hw[1], hw[0]))
        if not self.w.isOpened():
            raise DatasetFormatError(path, f"OpenCV cannot write {fourcc} video of size {hw[1]}x{hw[0]}")

    def write(self, frames: np.ndarray) -> None:
        for f in frames:
            self.w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        self.w.release()


def export_lerobot(
    src: str | Path, opts: LeRobotExportOptions, progress: Progress | None = None
) -> dict[str, Any]:
    """Write ``opts.out`` as a LeRobot v3.0 dataset; returns a summary dict."""
    pa = require_package("pyarrow")
    pq = require_package("pyarrow.parquet", "pyarrow")
    if opts.video_codec not in VIDEO_CODECS:
        raise ConfigError("--video-codec", opts.video_codec, f"must be one of {', '.join(VIDEO_CODECS)}")
    out = Path(opts.out)
    if out.exists() and not opts.overwrite:
        raise DatasetFormatError(out, "output exists (use --overwrite to replace it)")
    partial = out.with_name(out.name + ".partial")
    t0 = time.perf_counter()
    with GevrmFile(src) as ds:
        if opts.action_key not in ds.keys:
            raise DatasetFormatError(
                ds.path, f"no per-frame key {opts.action_key!r} for 'action' (has: {', '.join(ds.keys)})"
            )
        state_key = opts.state_key or next((k for k in (S.STATE, S.ROBOT_OBS) if k in ds.keys), None)
        if state_key is not None and state_key not in ds.keys:
            raise DatasetFormatError(ds.path, f"no per-frame key {state_key!r} for 'observation.state'")
        cams = list(opts.cameras) if opts.cameras is not None else ds.cameras
        for c in cams:
            if c not in ds.cameras:
                raise DatasetFormatError(ds.path, f"no camera {c!r} (has: {', '.join(ds.cameras) or 'none'})")
        fps = round(ds.fps)
        if fps <= 0 or abs(fps - ds.fps) > 1e-6:
            raise DatasetFormatError(
                ds.path, f"fps {ds.fps:g} is not a positive integer, as LeRobot requires"
            )
        names = {opts.action_key: "action", **({state_key: "observation.state"} if state_key else {})}
        for k in ds.keys:
            if k not in names and k not in SKIPPED_KEYS and ds.f[S.FRAMES][k].ndim <= 2:
                names[k] = k
        action_space = ds.attrs.get("action_space") or {}
        robot_type = opts.robot_type or (
            action_space.get("robot_type") if isinstance(action_space, dict) else None
        )

        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        try:
            summary = _write(ds, partial, names, cams, fps, robot_type, opts, pa, pq, ensure(progress))
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
    if out.exists():
        old = out.with_name(out.name + ".old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
        os.replace(partial, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(partial, out)
    summary.update({"src": str(src), "out": str(out), "seconds": time.perf_counter() - t0})
    return summary


def _write(
    ds: GevrmFile,
    root: Path,
    names: dict[str, str],
    cams: list[str],
    fps: int,
    robot_type: str | None,
    opts: LeRobotExportOptions,
    pa: Any,
    pq: Any,
    bar: Progress,
) -> dict[str, Any]:
    arrays, dtypes = _low_dim_arrays(ds, names)
    episodes = _EpisodeWriter(ds, root, names, arrays, cams, fps, opts.video_codec, pa, pq)
    bar.start(ds.n_frames, f"export {ds.path.name} → LeRobot v3.0")
    try:
        for e in range(ds.n_episodes):
            bar.advance(episodes.write(e))
    finally:
        episodes.close()

    ep_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes.rows), str(ep_path), compression="snappy")
    tasks_list = sorted(episodes.task_ids, key=episodes.task_ids.__getitem__)
    pq.write_table(_tasks_table(pa, tasks_list), str(root / "meta" / "tasks.parquet"))
    features, stats = _features_and_stats(ds, names, arrays, dtypes, cams, fps, opts, episodes)
    info_json = {
        "codebase_version": CODEBASE_VERSION,
        "fps": fps,
        "features": features,
        "total_episodes": ds.n_episodes,
        "total_frames": ds.n_frames,
        "total_tasks": len(tasks_list),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if cams else None,
        "robot_type": robot_type,
        "splits": {"train": f"0:{ds.n_episodes}"},
    }
    (root / "meta" / "info.json").write_text(json.dumps(info_json, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    data_files = episodes.data_files
    return {
        "episodes": ds.n_episodes,
        "frames": ds.n_frames,
        "tasks": len(tasks_list),
        "features": {lk: k for k, lk in names.items()},
        "cameras": {c: video_key(c) for c in cams},
        "video_codec": VIDEO_CODECS[opts.video_codec],
        "data_files": data_files.chunk * CHUNKS_SIZE + data_files.file + 1,
    }


def _low_dim_arrays(ds: GevrmFile, names: dict[str, str]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The exported per-frame arrays (floats as float32) and the dtype each is declared with."""
    g = ds.f[S.FRAMES]
    arrays = {k: g[k][...] for k in names}  # low-dim arrays are small next to the cameras
    dtypes = {
        k: ("float32" if np.issubdtype(a.dtype, np.floating) else str(a.dtype)) for k, a in arrays.items()
    }
    for k, a in arrays.items():
        if np.issubdtype(a.dtype, np.floating):
            arrays[k] = a.astype(np.float32)
    return arrays, dtypes


class _EpisodeWriter:
    """Appends episodes to the data parquet and camera mp4 files, rolling them over at LeRobot's size
    limits, and keeps each episode's metadata row and the implicit columns (for the stats)."""

    def __init__(
        self,
        ds: GevrmFile,
        root: Path,
        names: dict[str, str],
        arrays: dict[str, np.ndarray],
        cams: list[str],
        fps: int,
        video_codec: str,
        pa: Any,
        pq: Any,
    ) -> None:
        self.ds, self.root, self.names, self.arrays, self.cams = ds, root, names, arrays, cams
        self.fps, self.video_codec, self.pa, self.pq = fps, video_codec, pa, pq
        self.data_files, self.video_files = _Files(DATA_FILE_MB), {c: _Files(VIDEO_FILE_MB) for c in cams}
        self.pq_writer: Any = None
        self.vwriters: dict[str, _VideoWriter] = {}
        self.task_ids: dict[str, int] = {}
        self.rows: list[dict[str, Any]] = []
        self.all_ts: list[np.ndarray] = []
        self.all_fi: list[np.ndarray] = []
        self.all_ti: list[np.ndarray] = []

    def write(self, e: int) -> int:
        """Write episode ``e``; returns its frame count."""
        ds, names, pa = self.ds, self.names, self.pa
        s0, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
        tasks = frame_tasks(ds, s0, n)
        for t in tasks:
            self.task_ids.setdefault(t, len(self.task_ids))
        ti = np.asarray([self.task_ids[t] for t in tasks], np.int64)
        ts = (
            ds.f[S.FRAMES][S.TIMESTAMP][s0 : s0 + n].astype(np.float32)
            if S.TIMESTAMP in ds.keys
            else (np.arange(n) / self.fps).astype(np.float32)
        )
        fi = np.arange(n, dtype=np.int64)
        cols = {names[k]: _column(pa, self.arrays[k][s0 : s0 + n]) for k in names}
        cols.update(
            {
                "timestamp": pa.array(ts),
                "frame_index": pa.array(fi),
                "episode_index": pa.array(np.full(n, e, np.int64)),
                "index": pa.array(np.arange(s0, s0 + n, dtype=np.int64)),
                "task_index": pa.array(ti),
            }
        )
        table = pa.table(cols)
        self._append_table(table)
        row: dict[str, Any] = {
            "episode_index": e,
            "tasks": list(dict.fromkeys(tasks)),
            "length": n,
            "data/chunk_index": self.data_files.chunk,
            "data/file_index": self.data_files.file,
            "dataset_from_index": s0,
            "dataset_to_index": s0 + n,
        }
        self.data_files.bytes += table.nbytes
        for c in self.cams:
            row.update(self._append_video(c, s0, n))
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        for k in names:
            for stat, v in _stats(self.arrays[k][s0 : s0 + n].reshape(n, -1)).items():
                row[f"stats/{names[k]}/{stat}"] = v
        self.rows.append(row)
        self.all_ts.append(ts)
        self.all_fi.append(fi)
        self.all_ti.append(ti)
        return n

    def _append_table(self, table: Any) -> None:
        """Add one episode's rows (one row group, as LeRobot writes), in a new file when it would not fit."""
        if not self.data_files.room_for(table.nbytes):
            self.pq_writer.close()
            self.pq_writer = None
            self.data_files.next()
        if self.pq_writer is None:
            p = self.root / DATA_PATH.format(
                chunk_index=self.data_files.chunk, file_index=self.data_files.file
            )
            p.parent.mkdir(parents=True, exist_ok=True)
            self.pq_writer = self.pq.ParquetWriter(
                str(p), table.schema, compression="snappy", use_dictionary=True
            )
        self.pq_writer.write_table(table)

    def _append_video(self, c: str, s0: int, n: int) -> dict[str, Any]:
        """Add frames ``s0:s0+n`` of camera ``c`` to its mp4; returns the episode row's video fields."""
        frames = self.ds.read_frames(c, s0, s0 + n)
        vf = self.video_files[c]
        key = video_key(c)
        if not vf.room_for(frames.nbytes // 20):  # rough mp4 size: ~20x smaller than raw
            self.vwriters.pop(c).close()
            vf.next()
        if c not in self.vwriters:
            p = self.root / VIDEO_PATH.format(video_key=key, chunk_index=vf.chunk, file_index=vf.file)
            self.vwriters[c] = _VideoWriter(p, self.video_codec, self.fps, frames.shape[1:3])
        self.vwriters[c].write(frames)
        fields = {
            f"videos/{key}/chunk_index": vf.chunk,
            f"videos/{key}/file_index": vf.file,
            f"videos/{key}/from_timestamp": vf.frames / self.fps,
            f"videos/{key}/to_timestamp": (vf.frames + n) / self.fps,
        }
        vf.frames += n
        vf.bytes += frames.nbytes // 20
        return fields

    def close(self) -> None:
        if self.pq_writer is not None:
            self.pq_writer.close()
        for w in self.vwriters.values():
            w.close()


def _features_and_stats(
    ds: GevrmFile,
    names: dict[str, str],
    arrays: dict[str, np.ndarray],
    dtypes: dict[str, str],
    cams: list[str],
    fps: int,
    opts: LeRobotExportOptions,
    episodes: _EpisodeWriter,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """info.json's ``features`` and stats.json: low-dim arrays, cameras, then the implicit columns."""
    features: dict[str, Any] = {}
    for k, lk in names.items():
        shape = list(arrays[k].shape[1:]) or [1]
        features[lk] = {"dtype": dtypes[k], "shape": shape, "names": None}
    stats: dict[str, Any] = {names[k]: _stats(arrays[k].reshape(len(arrays[k]), -1)) for k in names}
    for c in cams:
        info = ds.camera_info(c)
        h, w = info["height"], info["width"]
        features[video_key(c)] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": VIDEO_CODECS[opts.video_codec],
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
        idx = sample_rows(ds.n_frames, IMAGE_STATS_FRAMES)
        stats[video_key(c)] = _image_stats(ds.read_frame_rows(c, idx))
    implicit = {
        "timestamp": ("float32", np.concatenate(episodes.all_ts)),
        "frame_index": ("int64", np.concatenate(episodes.all_fi)),
        "episode_index": ("int64", np.repeat(np.arange(ds.n_episodes), ds.episode_lengths)),
        "index": ("int64", np.concatenate([np.arange(s, s + n) for s, n in zip(ds.episode_starts, ds.episode_lengths)])),
        "task_index": ("int64", np.concatenate(episodes.all_ti)),
    }  # fmt: skip
    for k, (dt, v) in implicit.items():
        features[k] = {"dtype": dt, "shape": [1], "names": None}
        stats[k] = _stats(v.reshape(-1, 1))
    return features, stats
