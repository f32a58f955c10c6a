"""A generic teleoperation format → gevrm HDF5 (the spec users follow is datasets/teleop.md).

    gevrm ingest teleop ur5_demos/ --out ur5.h5 --resize 128 --workers 2

One folder per trajectory holding, per camera, ``<cam>.mp4`` (read with cv2.VideoCapture) or an
image folder ``<cam>/`` (png/jpg, ordered by the number in the file name); ``actions.npy`` or
``actions.csv`` (T, A); optional ``state.npy|csv`` (T, S), ``timestamps.npy|csv`` (T,),
``instruction.txt``; and ``meta.json`` (fps, cameras, action description) at the dataset root, per
trajectory, or both (the trajectory's keys override). Row t is frame t with the action issued
there; a trajectory with one frame more than actions gets a hold action on its last row.
E.g. the GEVRM paper's UR5 set: 640x480 third-person camera, 7-D relative pose + binary
gripper, 5 Hz, 20-120 steps per trajectory.
"""

from __future__ import annotations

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
    decode_jpeg_bytes,
    finalize_with_counts,
    run_with_counts,
    stack_frames,
)
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.progress import Progress

VIDEO_EXT = (".mp4", ".avi", ".mov", ".mkv")
IMAGE_EXT = (".png", ".jpg", ".jpeg")
ARRAY_NAMES = {"actions": S.ACTIONS, "state": S.STATE, "timestamps": S.TIMESTAMP}


@dataclass
class TeleopOptions(IngestOptions):
    require_instruction: bool = False
    """A trajectory without instruction.txt is an error (default: empty instruction, counted)."""


def read_meta(root: Path, traj: Path) -> dict[str, Any]:
    """Dataset meta.json updated by the trajectory's meta.json; ``fps`` is required."""
    meta: dict[str, Any] = {}
    for p in (root / "meta.json", traj / "meta.json"):
        if p.is_file():
            try:
                d = json.loads(p.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                raise DatasetFormatError(p, f"not valid JSON: {e}") from None
            if not isinstance(d, dict):
                raise DatasetFormatError(p, "must hold a JSON object")
            meta.update(d)
    if "fps" not in meta:
        raise DatasetFormatError(root / "meta.json", 'missing "fps" (e.g. {"fps": 5, "cameras": ["front"]})')
    try:
        meta["fps"] = float(meta["fps"])
    except (TypeError, ValueError):
        raise DatasetFormatError(root / "meta.json", f'"fps" must be a number, got {meta["fps"]!r}') from None
    return meta


def find_trajectories(root: Path) -> list[Path]:
    def is_traj(d: Path) -> bool:
        return any((d / f"actions{ext}").is_file() for ext in (".npy", ".csv"))

    if is_traj(root):
        return [root]
    key = lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]  # noqa: E731
    return sorted((d for d in root.iterdir() if d.is_dir() and is_traj(d)), key=key)


def read_csv(path: Path) -> np.ndarray:
    """A numeric CSV, with an optional header row; a bad cell names its line."""
    rows: list[list[float]] = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetFormatError(path, f"cannot read: {e}") from None
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            if i == 1 and not rows:
                continue  # header
            raise DatasetFormatError(path, f"line {i}: not a number in {line[:60]!r}") from None
    if rows and len({len(r) for r in rows}) > 1:
        raise DatasetFormatError(path, "rows have different numbers of columns")
    return np.asarray(rows, dtype=np.float64)


def read_array(traj: Path, name: str) -> np.ndarray | None:
    for ext in (".npy", ".csv"):
        p = traj / f"{name}{ext}"
        if p.is_file():
            if ext == ".csv":
                arr = read_csv(p)
            else:
                try:
                    arr = np.load(p, allow_pickle=False)
                except (ValueError, OSError, EOFError) as e:
                    raise DatasetFormatError(
                        p, f"not a readable numeric .npy (pickled objects are refused): {e}"
                    ) from None
            if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
                raise DatasetFormatError(p, f"expected numbers, got dtype {arr.dtype}")
            if name == "timestamps":
                arr = arr.reshape(-1)
            elif arr.ndim == 1:
                arr = arr[:, None]
            if arr.ndim != (1 if name == "timestamps" else 2):
                raise DatasetFormatError(p, f"expected a (T, D) array, got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise DatasetFormatError(p, "holds NaN or inf")
            return arr
    return None


def read_video(path: Path) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetFormatError(path, "cannot open video (corrupt, truncated or unsupported codec)")
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    if not frames:
        raise DatasetFormatError(path, "no decodable frames (corrupt or empty video)")
    if reported > len(frames):
        raise DatasetFormatError(
            path, f"video ends after {len(frames)} of its {reported} frames (truncated?)"
        )
    return stack_frames(frames, path)


def read_image_folder(d: Path) -> np.ndarray:
    files = [p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT]
    if not files:
        raise DatasetFormatError(d, "camera folder holds no png/jpg images")
    num = lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.stem)]  # noqa: E731
    frames = []
    for p in sorted(files, key=num):
        data = p.read_bytes()
        if p.suffix.lower() == ".png":
            img = (
                cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if b"IEND" in data[-16:]
                else None
            )
            if img is None:
                raise DatasetFormatError(p, "truncated or corrupt PNG")
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        else:
            frames.append(decode_jpeg_bytes(data, p))
    return stack_frames(frames, d)


def trajectory_cameras(traj: Path) -> list[str]:
    names = {p.stem for p in traj.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXT}
    names |= {
        p.name
        for p in traj.iterdir()
        if p.is_dir() and any(q.suffix.lower() in IMAGE_EXT for q in p.iterdir())
    }
    return sorted(names)


def read_camera(traj: Path, cam: str) -> np.ndarray:
    for ext in VIDEO_EXT:
        if (traj / f"{cam}{ext}").is_file():
            return read_video(traj / f"{cam}{ext}")
    if (traj / cam).is_dir():
        return read_image_folder(traj / cam)
    raise DatasetFormatError(traj / cam, f"missing camera (no {cam}.mp4 and no {cam}/ image folder)")


def hold_action(last: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
    """The padded action of a final frame: relative actions → zero motion with the gripper
    dimension held; absolute actions → the last action repeated."""
    act = meta.get("action") or {}
    if not act.get("relative", True):
        return last.copy()
    out = np.zeros_like(last)
    g = act.get("gripper_dim")
    if g is not None and -len(last) <= int(g) < len(last):
        out[int(g)] = last[int(g)]
    return out


def read_trajectory(root: Path, traj: Path, cams: list[str], fps: float, opts: TeleopOptions) -> Block:
    meta = read_meta(root, traj)
    if meta["fps"] != fps:
        raise DatasetFormatError(
            traj / "meta.json",
            f"fps {meta['fps']} differs from the dataset's {fps} (one file holds one rate)",
        )
    arrays = {k: read_array(traj, k) for k in ARRAY_NAMES}
    acts = arrays["actions"]
    if acts is None or len(acts) == 0:
        raise DatasetFormatError(traj / "actions", "no actions")
    want_dim = (meta.get("action") or {}).get("dim")
    if want_dim is not None and acts.shape[1] != int(want_dim):
        raise DatasetFormatError(
            traj / "actions", f"actions have {acts.shape[1]} columns, meta.json says action.dim={want_dim}"
        )
    images = {c: read_camera(traj, c) for c in cams}
    n_img = {c: len(v) for c, v in images.items()}
    if len(set(n_img.values())) > 1:
        raise DatasetFormatError(traj, f"mismatched frame counts between cameras: {n_img}")
    n = next(iter(n_img.values())) if n_img else len(acts)
    counts: dict[str, int] = {}
    if n == len(acts) + 1:
        acts = np.concatenate([acts, hold_action(acts[-1], meta)[None]])
        counts["padded_last_action"] = 1
    if len(acts) != n:
        raise DatasetFormatError(
            traj / "actions",
            f"mismatched lengths: {len(acts)} actions for {n} frames of {cams[0] if cams else '?'}",
        )
    frames: dict[str, np.ndarray] = {
        S.ACTIONS: acts.astype(np.float32),
        S.FRAME_ID: np.arange(n, dtype=np.int64),
    }
    for name in ("state", "timestamps"):
        a = arrays[name]
        if a is None:
            continue
        if len(a) != n:
            raise DatasetFormatError(
                traj / name, f"mismatched lengths: {len(a)} rows for {n} frames (one row per frame)"
            )
        frames[ARRAY_NAMES[name]] = a.astype(np.float64 if name == "timestamps" else np.float32)
    instr_p = traj / "instruction.txt"
    lines = (
        [
            ln.strip()
            for ln in instr_p.read_text(encoding="utf-8", errors="replace").splitlines()
            if ln.strip()
        ]
        if instr_p.is_file()
        else []
    )
    if not lines and opts.require_instruction:
        raise DatasetFormatError(instr_p, "missing or empty (required by --require-instruction)")
    task = str(meta.get("task", ""))
    piece = Piece(
        frames,
        prepare_cameras(images, opts),
        new_episode=True,
        source=str(traj),
        scene=str(meta.get("scene", "")),
        lang=[(0, n, lines[0] if lines else "", task)],
    )
    return Block([piece], info={"counts": counts})


def ingest_teleop(src: str | Path, opts: TeleopOptions, progress: Progress | None = None) -> IngestSummary:
    root = Path(src)
    if not root.is_dir():
        raise DatasetFormatError(
            root, "not a folder (expected a teleop dataset folder, see datasets/teleop.md)"
        )
    if not any(root.iterdir()):
        raise DatasetFormatError(root, "empty folder")
    trajs = find_trajectories(root)
    if not trajs:
        raise DatasetFormatError(
            root,
            "not a teleop dataset: no trajectory folder with actions.npy or actions.csv (see datasets/teleop.md)",
        )
    meta0 = read_meta(root, trajs[0])
    if opts.cameras is not None:
        cams = list(opts.cameras)
    elif meta0.get("cameras"):
        cams = [str(c) for c in meta0["cameras"]]
    else:
        cams = trajectory_cameras(trajs[0])
    summary = IngestSummary(out=str(opts.out), source_format="teleop")
    if not cams:
        summary.notes.append("no cameras found: low-dim data only")
    action_space = {
        "actions": (meta0.get("action") or {}).get("description", "as recorded (see meta.json)"),
        **{k: v for k, v in meta0.items() if k in ("action", "state", "robot")},
    }
    act = meta0.get("action") or {}
    if all(act.get(k) is not None for k in ("gripper_dim", "gripper_open", "gripper_closed")):
        action_space[S.GRIPPER_CONVENTION] = {
            S.ACTIONS: S.gripper_convention(
                int(act["gripper_dim"]), act["gripper_open"], act["gripper_closed"]
            )
        }
    writer = DatasetWriter(
        opts.out,
        source_format="teleop",
        fps=meta0["fps"],
        action_space=action_space,
        options={
            "src": str(root.resolve()),
            "cams": cams,
            "resize": opts.resize,
            "req": opts.require_instruction,
        },
        **opts.writer_kwargs(),
    )

    def read(item: Any) -> Block:
        return read_trajectory(root, Path(item), cams, meta0["fps"], opts)

    counts = run_with_counts([str(t) for t in trajs], read, writer, opts, summary, progress)
    if (root / "meta.json").is_file():
        writer.set_meta("meta.json", (root / "meta.json").read_text())
    path = finalize_with_counts(writer, summary, counts, hint="add instruction.txt")
    return finish_summary(summary, path)
