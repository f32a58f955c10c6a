"""Log a gevrm dataset to rerun: cameras on a frame timeline, actions/state as time series, language windows.

    segs = select_segments(ds, episode=0, max_frames=500)
    with open_recording("gevrm-viz-dataset", opts, blueprint=dataset_blueprint(...)) as rec:
        stats = log_dataset(rec, ds, segs)

Everything goes through ``rr.send_columns`` in blocks of frames (one chunk per block instead of one
message per frame), and images are JPEG: frames stored as JPEG are passed through byte-for-byte,
others are encoded once at ``jpeg_quality`` (docs/ecosystem.md §2.4: raw frames made LeRobot's viewer
8× bigger, #3054). Timelines: ``frame`` (index inside the episode), ``time`` (seconds since the
episode start, a *duration*, not a 1970 timestamp) and ``row`` (row in the file).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.errors import ConfigError
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.viz.png import encode_jpeg

ACTION_KEYS = (S.ACTIONS, S.REL_ACTIONS, S.RAW_ACTIONS)
# CALVIN dimension names (docs/calvin.md §1.3, §1.4); other sources get 0..D-1.
DIM_NAMES = {
    S.ACTIONS: ["x", "y", "z", "euler_x", "euler_y", "euler_z", "gripper"],
    S.REL_ACTIONS: ["dx", "dy", "dz", "d_euler_x", "d_euler_y", "d_euler_z", "gripper"],
    S.ROBOT_OBS: [
        "tcp_x", "tcp_y", "tcp_z", "tcp_euler_x", "tcp_euler_y", "tcp_euler_z", "gripper_width",
        *[f"joint_{i}" for i in range(1, 8)], "gripper_action",
    ],
}  # fmt: skip
BLOCK = 256


@dataclass(frozen=True)
class Segment:
    """Rows [start, stop) of episode ``episode``, logged under entity ``name``."""

    name: str
    episode: int
    start: int
    stop: int


def select_segments(
    ds: Any,
    episode: int | None = None,
    task: str | None = None,
    max_frames: int | None = None,
    max_segments: int = 8,
) -> list[Segment]:
    """What to log: one episode (default 0), or the language windows of one task (up to ``max_segments``)."""
    if episode is not None and task is not None:
        raise ConfigError("--episode/--task", (episode, task), "give one of them, not both")
    if max_frames is not None and max_frames < 1:
        raise ConfigError("--max-frames", max_frames, "must be >= 1")
    starts, lengths = ds.episode_starts, ds.episode_lengths
    if len(starts) == 0:
        raise ConfigError("dataset", str(ds.path), "has no episodes")
    cap = max_frames or 10**12
    if task is None:
        e = 0 if episode is None else int(episode)
        if not 0 <= e < len(starts):
            raise ConfigError("--episode", e, f"out of range: the dataset has episodes 0..{len(starts) - 1}")
        s = int(starts[e])
        return [Segment(f"episode_{e}", e, s, s + min(int(lengths[e]), cap))]
    lang = ds.lang
    rows = [i for i, t in enumerate(lang.task) if t == task]
    if not rows:
        known = sorted(set(lang.task))
        raise ConfigError(
            "--task", task, f"no language window has this task (tasks: {', '.join(known[:20])})"
        )
    segs = []
    for i in rows[:max_segments]:
        e, s, stop = int(lang.episode[i]), int(lang.start[i]), int(lang.end[i])
        segs.append(Segment(f"{task}_{len(segs)}", e, s, s + min(stop - s, cap)))
    return segs


def _lang_per_frame(ds: Any, seg: Segment) -> tuple[list[str], list[tuple[int, str]]]:
    """The instruction(s) active at each frame of ``seg``, and (frame, text) window starts."""
    lang = ds.lang
    n = seg.stop - seg.start
    texts: list[list[str]] = [[] for _ in range(n)]
    events: list[tuple[int, str]] = []
    ep_start = int(ds.episode_starts[seg.episode])
    for i in np.flatnonzero(lang.episode == seg.episode):
        a, b = max(int(lang.start[i]), seg.start), min(int(lang.end[i]), seg.stop)
        if a >= b:
            continue
        label = f"{lang.ann[i]}  [{lang.task[i]}, frames {int(lang.start[i]) - ep_start}–{int(lang.end[i]) - ep_start - 1}]"
        for t in range(a - seg.start, b - seg.start):
            texts[t].append(label)
        events.append((a - seg.start, label))
    return ["\n".join(t) for t in texts], sorted(events)


def _frame_blobs(ds: Any, cam: str, a: int, b: int, quality: int, pool: ThreadPoolExecutor) -> Future:
    """A future of the JPEG bytes of rows [a, b): stored JPEG passes through, anything else is encoded."""
    if ds.camera_info(cam)["codec"] == "jpeg":
        raw = ds.f[S.CAMERAS][cam][a:b]
        done: Future = Future()
        done.set_result([np.asarray(x, np.uint8).tobytes() for x in raw])
        return done
    frames = ds.read_frames(cam, a, b)
    return pool.submit(lambda: [encode_jpeg(f, quality) for f in frames])


def _send_images(rr: Any, rec: Any, name: str, idx: list[Any], blobs: dict[str, Future]) -> int:
    n = 0
    for c, fut in blobs.items():
        jpegs = fut.result()
        rec.send_columns(f"{name}/cameras/{c}", indexes=idx, columns=rr.EncodedImage.columns(blob=jpegs))
        n += len(jpegs)
    return n


def lowdim_groups(keys: list[str]) -> dict[str, list[str]]:
    """Per-frame keys grouped into plots: ``actions`` and ``state`` (index columns are left out)."""
    acts = [k for k in keys if k in ACTION_KEYS]
    state = [k for k in keys if k not in ACTION_KEYS and k not in S.INDEX_KEYS]
    return {g: ks for g, ks in (("actions", acts), ("state", state)) if ks}


def log_dataset(
    rec: Any,
    ds: Any,
    segments: list[Segment],
    cameras: list[str] | None = None,
    jpeg_quality: int = 85,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Log ``segments`` of ``ds`` to the recording ``rec``; return counts (frames, images, series)."""
    import rerun as rr

    cams = list(ds.cameras if cameras is None else cameras)
    for c in cams:
        if c not in ds.cameras:
            raise ConfigError("--camera", c, f"not in the dataset (has: {', '.join(ds.cameras)})")
    groups = lowdim_groups(list(ds.keys))
    fps = ds.fps or 1.0
    bar = ensure(progress)
    bar.start(sum(s.stop - s.start for s in segments), "log frames")
    counts = {"segments": len(segments), "frames": 0, "images": 0, "scalars": 0, "lang_windows": 0}
    with ThreadPoolExecutor(max_workers=1) as pool:
        for seg in segments:
            _log_segment(rr, rec, ds, seg, cams, groups, fps, jpeg_quality, pool, counts, bar)
    return counts


def _log_segment(
    rr: Any,
    rec: Any,
    ds: Any,
    seg: Segment,
    cams: list[str],
    groups: dict[str, list[str]],
    fps: float,
    jpeg_quality: int,
    pool: ThreadPoolExecutor,
    counts: dict[str, int],
    bar: Any,
) -> None:
    """One segment: static styling, then blocks of frames (images one block behind), then language."""
    ep_start = int(ds.episode_starts[seg.episode])
    for c in cams:
        rec.log(f"{seg.name}/cameras/{c}", rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
    for g, ks in groups.items():
        for k in ks:
            dim = int(np.prod(ds.f[S.FRAMES][k].shape[1:], dtype=np.int64))
            names = DIM_NAMES.get(k, [])
            names = names if len(names) == dim else [str(i) for i in range(dim)]
            rec.log(f"{seg.name}/{g}/{k}", rr.SeriesLines(names=names), static=True)
    rec.log(
        f"{seg.name}/info",
        rr.TextDocument(
            f"episode {seg.episode} of {ds.path.name}: rows {seg.start}–{seg.stop - 1} "
            f"(episode frames {seg.start - ep_start}–{seg.stop - ep_start - 1}), {fps:g} fps"
        ),
        static=True,
    )
    pending: tuple[str, list[Any], dict[str, Any]] | None = None
    for a in range(seg.start, seg.stop, BLOCK):
        b = min(a + BLOCK, seg.stop)
        frame = np.arange(a, b) - ep_start
        idx = [
            rr.TimeColumn("frame", sequence=frame),
            rr.TimeColumn("time", duration=frame / fps),
            rr.TimeColumn("row", sequence=np.arange(a, b)),
        ]
        # Encode this block's JPEGs on a worker thread (OpenCV releases the GIL) while the
        # main thread, the only one touching h5py, reads the next block.
        blobs = {c: _frame_blobs(ds, c, a, b, jpeg_quality, pool) for c in cams}
        for g, ks in groups.items():
            for k in ks:
                vals = np.asarray(ds.read(k, a, b), np.float64).reshape(b - a, -1)  # (T, D)
                rec.send_columns(f"{seg.name}/{g}/{k}", indexes=idx, columns=rr.Scalars.columns(scalars=vals))
                counts["scalars"] += vals.size
        if pending is not None:
            counts["images"] += _send_images(rr, rec, *pending)
        pending = (seg.name, idx, blobs)
        counts["frames"] += b - a
        bar.advance(b - a)
    if pending is not None:
        counts["images"] += _send_images(rr, rec, *pending)
    texts, events = _lang_per_frame(ds, seg)
    frame = np.arange(seg.start, seg.stop) - ep_start
    rec.send_columns(
        f"{seg.name}/lang/current",
        indexes=[rr.TimeColumn("frame", sequence=frame), rr.TimeColumn("time", duration=frame / fps)],
        columns=rr.TextDocument.columns(text=texts),
    )
    if events:
        ev_frame = np.asarray([f for f, _ in events]) + seg.start - ep_start
        rec.send_columns(
            f"{seg.name}/lang/events",
            indexes=[
                rr.TimeColumn("frame", sequence=ev_frame),
                rr.TimeColumn("time", duration=ev_frame / fps),
            ],
            columns=rr.TextLog.columns(text=[t for _, t in events]),
        )
    counts["lang_windows"] += len(events)


__all__ = ["ACTION_KEYS", "DIM_NAMES", "Segment", "log_dataset", "lowdim_groups", "select_segments"]
