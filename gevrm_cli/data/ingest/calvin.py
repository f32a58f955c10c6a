"""CALVIN split folder (``training/`` or ``validation/``) → gevrm HDF5.

    gevrm ingest calvin task_D_D/training --out calvin_d_train.h5 --resize 128x128 --workers 2

Reads one ``episode_XXXXXXX.npz`` per frame (keys and dtypes: docs/calvin.md §1.2; real files store
actions/obs as float64, kept as is), segments from ``ep_start_end_ids.npy`` (inclusive), scenes from
``scene_info.npy``, language windows from ``lang_annotations/auto_lang_ann.npy`` (``end`` exclusive as
the annotator writes it) and copies ``statistics.yaml`` / ``.hydra/merged_config.yaml`` verbatim.
Only frames inside segments are read (ABCD training holds a few stray validation frames outside).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.ingest.common import (
    Block,
    IngestOptions,
    IngestSummary,
    Piece,
    finish_summary,
    prepare_cameras,
    run_ingest,
)
from gevrm_cli.data.safe_pickle import load_npy, load_npz
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.progress import Progress

FRAME_RE = re.compile(r"^episode_(\d{7})\.npz$")
# Frames per work item (also the resume granularity inside long play segments). Small items keep
# the pipeline's fill and drain short (bench/README.md §2.5).
BLOCK = 32

# Expected per-frame shapes (docs/calvin.md §1.2); images are checked for rank/channels only since
# re-rendered datasets use other sizes.
LOWDIM_SHAPES = {"actions": (7,), "rel_actions": (7,), "robot_obs": (15,), "scene_obs": (24,)}
ACTION_SPACE = {
    "actions": "absolute TCP target: x, y, z (world, m), euler x, y, z (rad, world), gripper -1 close / 1 open",
    "rel_actions": "relative: clip(dpos, ±0.02 m)/0.02, clip(wrapped deuler, ±0.05 rad)/0.05, gripper ±1",
    S.GRIPPER_CONVENTION: {k: S.gripper_convention(6, 1.0, -1.0) for k in ("actions", "rel_actions")},
    "rel_scale": {"pos_m": 0.02, "orn_rad": 0.05},
    "dim": 7,
}


@dataclass
class CalvinOptions(IngestOptions):
    depth: bool = False
    """Also store depth_static/depth_gripper (float32) as per-frame arrays."""
    frame_range: tuple[int, int] | None = None
    """Only frame ids in [first, last] (inclusive, like ep_start_end_ids)."""
    lang_folder: str = "lang_annotations"
    require_lang: bool = True
    """A missing auto_lang_ann.npy is an error unless this is False (--no-lang)."""


def scene_letter(name: str) -> str:
    m = re.fullmatch(r"calvin_scene_([A-Z])", name)
    return m.group(1) if m else name


def _list_frames(root: Path) -> np.ndarray:
    ids = [int(m.group(1)) for p in root.iterdir() if (m := FRAME_RE.match(p.name))]
    return np.array(sorted(ids), dtype=np.int64)


def _segments(root: Path, ids: np.ndarray, notes: list[str]) -> np.ndarray:
    p = root / "ep_start_end_ids.npy"
    if p.exists():
        seg = np.asarray(load_npy(p))
        if seg.ndim != 2 or seg.shape[1] != 2:
            raise DatasetFormatError(
                p, f"expected an (n, 2) array of inclusive [start, end] ids, got shape {seg.shape}"
            )
        seg = seg.astype(np.int64)
        if (seg[:, 1] < seg[:, 0]).any():
            raise DatasetFormatError(p, "a segment ends before it starts")
        return seg[np.argsort(seg[:, 0])]
    # No index file: contiguous runs of frame files are the segments (said in the summary).
    notes.append("ep_start_end_ids.npy missing: segments derived from contiguous frame ids")
    breaks = np.flatnonzero(np.diff(ids) != 1)
    starts = np.r_[ids[0], ids[breaks + 1]]
    ends = np.r_[ids[breaks], ids[-1]]
    return np.stack([starts, ends], 1)


def _scene_ranges(root: Path, notes: list[str]) -> list[tuple[str, int, int]]:
    p = root / "scene_info.npy"
    if not p.exists():
        notes.append("scene_info.npy missing: scene id left empty")
        return []
    info = load_npy(p)
    if not isinstance(info, dict):
        raise DatasetFormatError(p, "expected a pickled dict {scene_name: [first_id, last_id]}")
    return [(scene_letter(str(k)), int(v[0]), int(v[1])) for k, v in info.items()]


def _scene_of(fid: int, ranges: list[tuple[str, int, int]]) -> str:
    for name, a, b in ranges:
        if a <= fid <= b:
            return name
    return ""


def read_lang(root: Path, folder: str) -> dict[str, Any] | None:
    p = root / folder / "auto_lang_ann.npy"
    if not p.exists():
        return None
    d = load_npy(p)
    try:
        lang, info = d["language"], d["info"]
        ann, task, indx = list(lang["ann"]), list(lang["task"]), [tuple(map(int, w)) for w in info["indx"]]
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetFormatError(
            p, f"unexpected layout (need language.ann/task and info.indx): {e}"
        ) from None
    if not (len(ann) == len(task) == len(indx)):
        raise DatasetFormatError(p, f"mismatched lengths: {len(ann)} ann, {len(task)} task, {len(indx)} indx")
    emb = lang.get("emb")
    if emb is not None:
        emb = np.asarray(emb, dtype=np.float32).reshape(len(ann), -1)
    return {
        "ann": [str(a) for a in ann],
        "task": [str(t) for t in task],
        "indx": indx,
        "emb": emb,
        "path": str(p),
    }


def _read_block(item: tuple[str, int, int, int, str, bool], opts: CalvinOptions) -> Block:
    """One work item: frames [a, b] (inclusive) of one segment."""
    root_s, seg_i, a, b, scene, first = item
    root = Path(root_s)
    cams = [c for c in S.CALVIN_CAMERAS if opts.cameras is None or c in opts.cameras]
    keys = list(LOWDIM_SHAPES) + (list(S.CALVIN_DEPTH) if opts.depth else [])
    runs: list[dict[str, list]] = []
    cur: dict[str, list] | None = None
    skipped: list[tuple[str, str]] = []
    last_bad = False
    for fid in range(a, b + 1):
        p = root / f"episode_{fid:07d}.npz"
        try:
            z = load_npz(p, keys=[*keys, *cams])
            row = _check_frame(p, z, cams, keys)
        except DatasetFormatError as e:
            if not opts.skip_bad:
                raise
            skipped.append((e.path, e.problem))
            cur = None  # a hole splits the segment into two episodes
            last_bad = True
            continue
        last_bad = False
        if cur is None:
            cur = {k: [] for k in [*keys, *cams, S.FRAME_ID]}
            cur["_first"] = [fid]
            runs.append(cur)
        for k, v in row.items():
            cur[k].append(v)
        cur[S.FRAME_ID].append(fid)
    pieces = []
    for j, r in enumerate(runs):
        frames = {k: np.stack(r[k]) for k in keys}
        frames[S.FRAME_ID] = np.asarray(r[S.FRAME_ID], dtype=np.int64)
        cameras = prepare_cameras({c: np.stack(r[c]) for c in cams}, opts)
        new = (first and j == 0) or j > 0 or (j == 0 and r["_first"][0] != a)
        pieces.append(
            Piece(frames, cameras, new_episode=new, source=f"segment{seg_i}:{r['_first'][0]}", scene=scene)
        )
    return Block(pieces, end_episode=last_bad, skipped=skipped)


def _check_frame(
    p: Path, z: dict[str, np.ndarray], cams: list[str], keys: list[str]
) -> dict[str, np.ndarray]:
    row: dict[str, np.ndarray] = {}
    for k in keys:
        if k not in z:
            raise DatasetFormatError(p, f"missing key {k!r}")
        v = z[k]
        want = LOWDIM_SHAPES.get(k)
        if want is not None and v.shape != want:
            raise DatasetFormatError(p, f"{k} has shape {v.shape}, expected {want}")
        row[k] = v.astype(np.float32) if k in S.CALVIN_DEPTH else v
    for c in cams:
        if c not in z:
            raise DatasetFormatError(p, f"missing camera {c!r}")
        v = z[c]
        if v.dtype != np.uint8 or v.ndim != 3 or v.shape[2] != 3:
            raise DatasetFormatError(p, f"{c} must be uint8 (H, W, 3), got {v.dtype} {v.shape}")
        row[c] = v
    return row


def ingest_calvin(src: str | Path, opts: CalvinOptions, progress: Progress | None = None) -> IngestSummary:
    root = Path(src)
    if not root.is_dir():
        raise DatasetFormatError(
            root, "not a folder (expected a CALVIN split folder such as task_D_D/training)"
        )
    summary = IngestSummary(out=str(opts.out), source_format="calvin")
    segs = _selected_segments(root, opts, summary.notes)
    lang = read_lang(root, opts.lang_folder)
    if lang is None and opts.require_lang:
        raise DatasetFormatError(
            root / opts.lang_folder / "auto_lang_ann.npy",
            "missing (language annotations); pass --no-lang to ingest without them",
        )
    ranges = _scene_ranges(root, summary.notes)

    items = []
    for s, (a, b) in enumerate(segs):
        for j, start in enumerate(range(int(a), int(b) + 1, BLOCK)):
            end = min(start + BLOCK - 1, int(b))
            items.append((str(root), s, start, end, _scene_of(start, ranges), j == 0))
    # scene boundaries inside a block are not expected (scene ranges align with segments in CALVIN).
    total = int(sum(b - a + 1 for a, b in segs))
    writer = DatasetWriter(
        opts.out,
        source_format="calvin",
        fps=30.0,
        action_space=ACTION_SPACE,
        options={
            "src": str(root.resolve()),
            "cams": opts.cameras,
            "resize": opts.resize,
            "depth": opts.depth,
            "range": opts.frame_range,
        },
        **opts.writer_kwargs(),
    )

    def read(item: Any) -> Block:
        return _read_block(item, opts)

    run_ingest(
        items,
        read,
        writer,
        opts,
        summary,
        progress,
        total_frames=total,
        frames_of=lambda it: it[3] - it[2] + 1,
    )
    if writer._ep_start is not None:
        writer.end_episode()

    emb_rows: list[int] = []
    dropped = 0
    if lang is not None:
        emb_rows, dropped = _add_lang_windows(writer, lang, summary.notes)
    _copy_meta(writer, root, opts.lang_folder)
    if ranges:
        writer.set_attr("scene_info", {n: [a, b] for n, a, b in ranges})
    embs = None
    if lang is not None and lang["emb"] is not None:
        embs = {opts.lang_folder: lang["emb"][emb_rows]}
    path = writer.finalize(lang_embeddings=embs)
    summary.extra["language_windows_dropped"] = dropped
    return finish_summary(summary, path)


def _selected_segments(root: Path, opts: CalvinOptions, notes: list[str]) -> np.ndarray:
    """The (start, end) frame ids (inclusive) to ingest: the split's segments cut to ``--frames``,
    refused when one points at a missing frame file (unless ``--skip-bad``)."""
    ids = _list_frames(root)
    if len(ids) == 0:
        hint = (
            " (it holds training/ and validation/: pass one of them)" if (root / "training").is_dir() else ""
        )
        raise DatasetFormatError(root, f"no episode_XXXXXXX.npz frame files: not a CALVIN split folder{hint}")
    segs = _segments(root, ids, notes)
    if opts.frame_range is not None:
        lo, hi = opts.frame_range
        if hi < lo:
            raise ConfigError("--frames", f"{lo}:{hi}", "end before start")
        segs = np.stack([np.maximum(segs[:, 0], lo), np.minimum(segs[:, 1], hi)], 1)
        segs = segs[segs[:, 1] >= segs[:, 0]]
        if len(segs) == 0:
            raise ConfigError("--frames", f"{lo}:{hi}", f"selects no frames inside the segments of {root}")
    have = set(ids.tolist())
    for s, (a, b) in enumerate(segs):
        missing = [f for f in range(int(a), int(b) + 1) if f not in have]
        if missing and not opts.skip_bad:
            raise DatasetFormatError(
                root / f"episode_{missing[0]:07d}.npz",
                f"segment {s} [{a}, {b}] points at {len(missing)} missing frame file(s), first this one",
            )
    return segs


def _add_lang_windows(writer: DatasetWriter, lang: dict[str, Any], notes: list[str]) -> tuple[list[int], int]:
    """Language windows: frame ids → rows; a window must lie inside one ingested episode. Returns
    the annotation rows kept (for their embeddings) and the number dropped."""
    emb_rows: list[int] = []
    dropped = 0
    writer.flush_rows()
    fids = writer.f[S.FRAMES][S.FRAME_ID][...]
    starts = writer.f[S.EPISODES]["start"][...]
    lengths = writer.f[S.EPISODES]["length"][...]
    for i, ((a, e), ann, task) in enumerate(zip(lang["indx"], lang["ann"], lang["task"])):
        r0 = int(np.searchsorted(fids, a))
        r1 = int(np.searchsorted(fids, e - 1))  # last frame of the window (end is exclusive)
        if r0 >= len(fids) or r1 >= len(fids) or fids[r0] != a or fids[r1] != e - 1:
            dropped += 1
            continue
        ep = int(np.searchsorted(starts, r0, side="right") - 1)
        if r1 >= starts[ep] + lengths[ep] or r1 - r0 != e - 1 - a:
            dropped += 1
            continue
        writer.add_lang(ep, r0, r1 + 1, ann, task)
        emb_rows.append(i)
    if dropped:
        notes.append(f"{dropped} language window(s) fall outside the ingested frames and were dropped")
    writer.set_attr("lang_end", "exclusive (auto_lang_ann indx end = start + length)")
    writer.set_attr("lang_source", lang["path"])
    return emb_rows, dropped


def _copy_meta(writer: DatasetWriter, root: Path, lang_folder: str) -> None:
    """statistics.yaml, the Hydra config and the validation instructions, copied verbatim."""
    for name, rel in (
        ("statistics.yaml", "statistics.yaml"),
        ("merged_config.yaml", ".hydra/merged_config.yaml"),
    ):
        if (root / rel).is_file():
            writer.set_meta(name, (root / rel).read_text())
    val_emb = root / lang_folder / "embeddings.npy"
    if val_emb.is_file():
        d = load_npy(val_emb)
        if isinstance(d, dict):
            writer.set_meta(
                "validation_instructions.json",
                json.dumps({str(k): [str(a) for a in v.get("ann", [])] for k, v in d.items()}),
            )
