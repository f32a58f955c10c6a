"""A LeRobotDataset folder (v2.0/v2.1 or v3.0) → gevrm HDF5.

    gevrm ingest lerobot ~/.cache/huggingface/lerobot/lerobot/pusht --out pusht.h5 --workers 2

Reads ``meta/info.json`` (fps, features, path templates), the episode table (v2: ``meta/episodes.jsonl``;
v3: ``meta/episodes/*/*.parquet`` with data/video file indices and timestamps), tasks (v2:
``meta/tasks.jsonl``; v3: ``meta/tasks.parquet``), the parquet frames and the mp4 videos
(decoded with cv2; layout: docs/ecosystem.md §1). One gevrm episode per LeRobot episode:

* ``action`` → ``actions``, ``observation.state`` → ``state``, ``timestamp`` → ``timestamp``,
  ``frame_index`` → ``frame_id``; other numeric features keep their name with ``.`` → ``_``.
* video/image features ``observation.images.<cam>`` → camera ``<cam>``.
* one language window per run of equal ``task_index`` (normally one per episode), ann = the task.

Needs pyarrow (installed with rerun-sdk). Videos are decoded by OpenCV's FFmpeg (its wheel decodes
AV1, LeRobot's default, with dav1d); a codec it cannot decode is an error suggesting a re-encode.
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.ingest.common import (
    Block,
    IngestOptions,
    IngestSummary,
    Piece,
    finish_summary,
    prepare_cameras,
)
from gevrm_cli.data.ingest.episodic import (
    finalize_with_counts,
    run_with_counts,
    stack_frames,
)
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError, require_package
from gevrm_cli.progress import Progress

IMPLICIT = ("timestamp", "frame_index", "episode_index", "index", "task_index")
RENAME = {
    "action": S.ACTIONS,
    "observation.state": S.STATE,
    "timestamp": S.TIMESTAMP,
    "frame_index": S.FRAME_ID,
}


@dataclass
class LeRobotOptions(IngestOptions):
    """The common ingest options; LeRobot needs no others (fps, features and cameras come from
    meta/info.json)."""


def camera_name(key: str) -> str:
    return re.sub(r"^observation\.images?\.", "", key).replace(".", "_")


def frame_key(key: str) -> str:
    return RENAME.get(key, key.replace(".", "_"))


def _read_json(p: Path) -> Any:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise DatasetFormatError(p, f"cannot read JSON: {e}") from None


def _read_jsonl(p: Path) -> list[dict[str, Any]]:
    out = []
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(p, f"cannot read: {e}") from None
    for i, line in enumerate(lines, 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except ValueError as e:
                raise DatasetFormatError(p, f"line {i}: not JSON: {e}") from None
    return out


def _read_parquet(
    p: Path, columns: list[str] | None = None, filters: list[tuple[str, str, Any]] | None = None
) -> Any:
    pq = require_package("pyarrow.parquet", "pyarrow")
    if not p.is_file():
        raise DatasetFormatError(p, "missing parquet file")
    try:
        return pq.read_table(p, columns=columns, filters=filters)
    except Exception as e:  # pyarrow raises ArrowInvalid/OSError for footer-less files
        raise DatasetFormatError(p, f"corrupt or truncated parquet: {str(e).splitlines()[0]}") from None


def load_info(root: Path) -> dict[str, Any]:
    p = root / "meta" / "info.json"
    if not p.is_file():
        raise DatasetFormatError(root, "not a LeRobot dataset: no meta/info.json")
    info = _read_json(p)
    for k in ("codebase_version", "fps", "features", "data_path"):
        if k not in info:
            raise DatasetFormatError(p, f"missing {k!r}")
    v = str(info["codebase_version"])
    if not re.match(r"^v(2\.[01]|3\.0)$", v):
        raise DatasetFormatError(
            p,
            f"codebase_version {v} is not supported (v2.0, v2.1, v3.0); convert it with lerobot's conversion script",
        )
    return info


def load_episodes(root: Path, info: dict[str, Any]) -> list[dict[str, Any]]:
    """Episode rows (v3 columns; v2 rows get the same keys filled from the path templates)."""
    if str(info["codebase_version"]).startswith("v2"):
        eps = _read_jsonl(root / "meta" / "episodes.jsonl")
        return sorted(eps, key=lambda e: int(e["episode_index"]))
    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not files:
        raise DatasetFormatError(root / "meta" / "episodes", "no episode parquet files")
    rows: list[dict[str, Any]] = []
    for f in files:
        cols = [c for c in _read_parquet(f).column_names if not c.startswith("stats/")]
        rows.extend(_read_parquet(f, cols).to_pylist())
    return sorted(rows, key=lambda e: int(e["episode_index"]))


def load_tasks(root: Path, info: dict[str, Any]) -> dict[int, str]:
    if str(info["codebase_version"]).startswith("v2"):
        p = root / "meta" / "tasks.jsonl"
        return {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(p)} if p.is_file() else {}
    p = root / "meta" / "tasks.parquet"
    if not p.is_file():
        return {}
    t = _read_parquet(p)
    name = next((c for c in ("task", "__index_level_0__") if c in t.column_names), None)
    if name is None or "task_index" not in t.column_names:
        raise DatasetFormatError(p, "expected columns task_index and task (or the task as the index)")
    return {int(i): str(s) for i, s in zip(t.column("task_index").to_pylist(), t.column(name).to_pylist())}


def _column(table: Any, key: str, n: int, source: str) -> np.ndarray:
    col = table.column(key).combine_chunks()
    try:
        import pyarrow as pa

        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            arr = np.asarray(
                col.to_pylist(), dtype=np.float64 if pa.types.is_floating(col.type.value_type) else None
            )
        else:
            arr = col.to_numpy(zero_copy_only=False)
    except (ValueError, TypeError) as e:
        raise DatasetFormatError(source, f"column {key!r} is not a regular numeric array: {e}") from None
    if len(arr) != n:
        raise DatasetFormatError(source, f"column {key!r} has {len(arr)} rows, expected {n}")
    return arr


def read_video_range(path: Path, start: int, count: int) -> np.ndarray:
    """RGB frames [start, start + count) of a video (accurate frame seek of OpenCV's FFmpeg)."""
    if not path.is_file():
        raise DatasetFormatError(path, "missing video file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetFormatError(
            path,
            "cannot open video (corrupt, or a codec this OpenCV build cannot decode: re-encode with ffmpeg -c:v libx264)",
        )
    if start:
        cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    frames = []
    while len(frames) < count:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    if len(frames) != count:
        raise DatasetFormatError(
            path,
            f"mismatched lengths: video has {len(frames)} decodable frames from frame {start}, the episode needs {count}",
        )
    return stack_frames(frames, path)


def _chunk(info: dict[str, Any], ep: int) -> int:
    return ep // int(info.get("chunks_size", 1000))


def read_episode(
    root: Path,
    info: dict[str, Any],
    ep: dict[str, Any],
    tasks: dict[int, str],
    cams: dict[str, str],
    opts: LeRobotOptions,
) -> Block:
    e = int(ep["episode_index"])
    v2 = str(info["codebase_version"]).startswith("v2")
    fps = float(info["fps"])
    if v2:
        data_p = root / info["data_path"].format(episode_chunk=_chunk(info, e), episode_index=e)
    else:
        data_p = root / info["data_path"].format(
            chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"])
        )
    # v3 files hold many episodes: read only this one's rows (row groups pruned by their statistics)
    table = _read_parquet(data_p) if v2 else _read_parquet(data_p, filters=[("episode_index", "=", e)])
    n = table.num_rows
    src = f"{data_p} (episode {e})"
    if n == 0:
        raise DatasetFormatError(src, "episode has no frames")
    if "length" in ep and int(ep["length"]) != n:
        raise DatasetFormatError(
            src, f"mismatched lengths: {n} parquet rows, the episode table says {ep['length']}"
        )
    frames: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray] = {}
    for key, feat in info["features"].items():
        dtype = feat.get("dtype")
        if dtype == "video":
            if key not in cams:
                continue
            if v2:
                vp = root / info["video_path"].format(
                    episode_chunk=_chunk(info, e), video_key=key, episode_index=e
                )
                start = 0
            else:
                vp = root / info["video_path"].format(
                    video_key=key,
                    chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                    file_index=int(ep[f"videos/{key}/file_index"]),
                )
                start = round(float(ep[f"videos/{key}/from_timestamp"]) * fps)
            images[cams[key]] = read_video_range(vp, start, n)
        elif dtype == "image":
            if key not in cams:
                continue
            blobs = table.column(key).to_pylist()
            imgs = []
            for j, b in enumerate(blobs):
                data = b.get("bytes") if isinstance(b, dict) else None
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
                if img is None:
                    raise DatasetFormatError(src, f"{key} row {j}: missing or corrupt image bytes")
                imgs.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            images[cams[key]] = stack_frames(imgs, src)
        elif key in table.column_names and key not in ("episode_index", "index", "task_index"):
            arr = _column(table, key, n, src)
            if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
                continue  # strings and other non-numeric columns have no per-frame slot
            if key == "timestamp":
                arr = arr.astype(np.float64).reshape(n)
            elif key == "frame_index":
                arr = arr.astype(np.int64).reshape(n)
            elif np.issubdtype(arr.dtype, np.floating):
                arr = arr.astype(np.float32)
            frames[frame_key(key)] = arr
    ti = (
        np.asarray(table.column("task_index").to_numpy()).astype(np.int64)
        if "task_index" in table.column_names
        else np.zeros(n, np.int64)
    )
    ep_tasks = [str(t) for t in (ep.get("tasks") or [])]
    windows = []
    bounds = [0, *(np.flatnonzero(np.diff(ti)) + 1).tolist(), n]
    for a, b in itertools.pairwise(bounds):
        ann = tasks.get(int(ti[a]), ep_tasks[0] if ep_tasks else "")
        windows.append((a, b, ann, ""))
    piece = Piece(
        frames, prepare_cameras(images, opts), new_episode=True, source=f"episode_{e:06d}", lang=windows
    )
    return Block([piece])


def ingest_lerobot(src: str | Path, opts: LeRobotOptions, progress: Progress | None = None) -> IngestSummary:
    root = Path(src)
    if not root.is_dir():
        raise DatasetFormatError(root, "not a folder (expected a LeRobotDataset root with meta/info.json)")
    if not any(root.iterdir()):
        raise DatasetFormatError(root, "empty folder")
    require_package("pyarrow")
    info = load_info(root)
    episodes = load_episodes(root, info)
    if not episodes:
        raise DatasetFormatError(root / "meta", "the dataset has no episodes")
    tasks = load_tasks(root, info)
    visual = {k: camera_name(k) for k, f in info["features"].items() if f.get("dtype") in ("video", "image")}
    cams = {k: c for k, c in visual.items() if opts.cameras is None or c in opts.cameras}
    if opts.cameras is not None and len(cams) != len(opts.cameras):
        missing = sorted(set(opts.cameras) - set(cams.values()))
        raise DatasetFormatError(
            root / "meta" / "info.json",
            f"no camera {', '.join(missing)} (has: {', '.join(visual.values()) or 'none'})",
        )
    summary = IngestSummary(out=str(opts.out), source_format=f"lerobot-{info['codebase_version']}")
    feats = info["features"]
    action_space = {
        "actions": f"LeRobot 'action' {feats.get('action', {}).get('names')}",
        "state": f"LeRobot 'observation.state' {feats.get('observation.state', {}).get('names')}",
        "robot_type": info.get("robot_type"),
    }
    writer = DatasetWriter(
        opts.out,
        source_format=f"lerobot-{info['codebase_version']}",
        fps=float(info["fps"]),
        action_space=action_space,
        options={"src": str(root.resolve()), "cams": sorted(cams), "resize": opts.resize},
        **opts.writer_kwargs(),
    )

    def read(item: Any) -> Block:
        return read_episode(root, info, episodes[item], tasks, cams, opts)

    lengths = [int(e.get("length", 0)) for e in episodes]
    total = sum(lengths) or None
    counts = run_with_counts(
        list(range(len(episodes))), read, writer, opts, summary, progress, total, lengths.__getitem__
    )
    writer.set_meta("info.json", (root / "meta" / "info.json").read_text())
    path = finalize_with_counts(writer, summary, counts, hint="the episode has no task")
    return finish_summary(summary, path)
