"""BridgeData V2 (raw, numpy or RLDS) → gevrm HDF5.

    gevrm ingest bridge bridgedata_raw/bridge_data_v2 --out bridge.h5 --resize 128 --workers 2
    gevrm ingest bridge bridgedata_numpy_256 --out bridge.h5 --format numpy
    gevrm ingest bridge bridge_dataset/1.0.0 --out bridge.h5 --split train

Formats (docs/bridge_policy.md §1.1–1.3), one gevrm episode per trajectory:

* raw: ``.../traj<N>/images<k>/im_<t>.jpg`` (T+1 frames), ``obs_dict.pkl`` (``full_state`` (T+1, 7)),
  ``policy_out.pkl`` (T commanded actions), ``lang.txt``. Dated folders before 2021-07-23 get the
  converter's latency fix (drop the first frame and the last action).
* numpy: ``out.npy`` lists of trajectory dicts (observations / next_observations / actions / language).
* rlds: ``bridge_dataset`` TFRecord shards (see rlds.py); T steps, the final frame is not stored.

Per-frame keys: ``state`` (full_state), ``raw_actions`` (commanded, continuous gripper) and
``actions`` relabelled like jaxrl_m's ``bridge_dataset.py`` (``relabel_actions=True``): reached-state
deltas ``state[t+1, :6] - state[t, :6]`` (no angle wrapping) and the gripper binarised
(> 0.95 → 1, < 0.05 → 0, in-between values take the next decided value). Row t's action leads from
frame t to frame t+1; the last row of an episode has no successor and holds (zero motion,
gripper unchanged). All pickles go through the restricted unpickler.
"""

from __future__ import annotations

import datetime as _dt
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.ingest import rlds
from gevrm_cli.data.ingest.bridge_common import (
    DATE_RE,
    BridgeOptions,
    lang_windows,
    relabel_actions,
    task_from_path,
)
from gevrm_cli.data.ingest.common import (
    Block,
    IngestSummary,
    Piece,
    finish_summary,
    prepare_cameras,
)
from gevrm_cli.data.ingest.episodic import (
    finalize_with_counts,
    read_jpeg,
    run_with_counts,
    stack_frames,
)
from gevrm_cli.data.ingest.tfrecord import scan_tfrecord
from gevrm_cli.data.safe_pickle import load_npy, load_pickle
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.progress import Progress

FPS = 5.0  # WidowX move_duration 0.2 s
LATENCY_FIX_BEFORE = _dt.date(2021, 7, 23)
CAM_RE = re.compile(r"^images(\d+)$")
IM_RE = re.compile(r"^im_(\d+)\.jpe?g$", re.IGNORECASE)
ACTION_SPACE = {
    "actions": "relabelled (jaxrl_m bridge_dataset.py): state[t+1,:6] - state[t,:6] (m, rad, no wrapping), gripper binarised 1 open / 0 closed; last row of an episode: zero motion, gripper held",
    "raw_actions": "commanded policy_out actions: dx, dy, dz, droll, dpitch, dyaw (EE frame, world axes), gripper in [0, 1] (1 open); last row of a raw/numpy episode: zero motion, gripper held",
    "state": "full_state: x, y, z (m), roll, pitch, yaw (rad, relative to the default EE rotation), gripper (1 open)",
    S.GRIPPER_CONVENTION: {k: S.gripper_convention(6, 1.0, 0.0) for k in ("actions", "raw_actions")},
    "dim": 7,
    "normalization_reference": {
        "ACT_MEAN": [
            1.9296819e-04,
            1.3667766e-04,
            -1.4583133e-04,
            -1.8390431e-04,
            -3.0808983e-04,
            2.7425270e-04,
            5.9716219e-01,
        ],
        "ACT_STD": [0.00912848, 0.0127196, 0.01229497, 0.02606696, 0.02875283, 0.07807977, 0.48710242],
    },
}


# ---------------------------------------------------------------------------------- language
def parse_lang(text: str) -> list[str]:
    """lang.txt lines, stripped, without the ``confidence`` metadata lines and blanks."""
    return [ln.strip() for ln in text.splitlines() if ln.strip() and "confidence" not in ln]


# ---------------------------------------------------------------------------------- raw
def raw_cameras(traj: Path) -> list[str]:
    return sorted(
        (p.name for p in traj.iterdir() if p.is_dir() and CAM_RE.match(p.name)), key=lambda s: int(s[6:])
    )


def find_raw_trajectories(root: Path) -> list[Path]:
    """Folders holding ``obs_dict.pkl`` or ``policy_out.pkl`` or an ``images0`` folder."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        if "obs_dict.pkl" in filenames or "policy_out.pkl" in filenames or "images0" in dirnames:
            out.append(Path(dirpath))
            dirnames[:] = []
    return sorted(out, key=_natural_key)


def _natural_key(p: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(p))]


def dated_folder_date(traj: Path) -> _dt.date | None:
    for part in reversed(traj.parts):
        m = DATE_RE.match(part)
        if m:
            try:
                return _dt.date(int(m.group(1)), int(m.group(2)), int(m.group(3)))
            except ValueError:
                return None
    return None


def _as_rows(x: Any, source: Path, what: str, dim: int = 7) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetFormatError(source, f"{what} is not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DatasetFormatError(source, f"{what} has shape {arr.shape}, expected (T, {dim})")
    if not np.isfinite(arr).all():
        raise DatasetFormatError(source, f"{what} holds NaN or inf")
    return arr


def read_raw_trajectory(traj: Path, cams: list[str], opts: BridgeOptions) -> Block:
    """One raw trajectory folder → one episode."""
    counts: dict[str, int] = {}
    obs_p, pol_p = traj / "obs_dict.pkl", traj / "policy_out.pkl"
    for p in (obs_p, pol_p):
        if not p.is_file():
            raise DatasetFormatError(
                p, "missing (every raw Bridge trajectory has obs_dict.pkl and policy_out.pkl)"
            )
    obs = load_pickle(obs_p)
    if not isinstance(obs, dict) or not ("full_state" in obs or "state" in obs):
        raise DatasetFormatError(obs_p, "expected a dict with a 'full_state' entry")
    state = _as_rows(obs["full_state"] if "full_state" in obs else obs["state"], obs_p, "full_state")
    pol = load_pickle(pol_p)
    if not isinstance(pol, (list, tuple)):
        raise DatasetFormatError(
            pol_p, "expected a list of per-step actions (dicts with 'actions' or arrays)"
        )
    try:
        raw_list = [p["actions"] if isinstance(p, dict) else p for p in pol]
    except KeyError:
        raise DatasetFormatError(pol_p, "a step dict has no 'actions' entry") from None
    raw = _as_rows(raw_list, pol_p, "policy_out actions") if raw_list else np.zeros((0, 7))
    images: dict[str, np.ndarray] = {}
    for cam in cams:
        d = traj / cam
        if not d.is_dir():
            raise DatasetFormatError(d, "missing camera folder")
        files = {int(m.group(1)): d / n for n in os.listdir(d) if (m := IM_RE.match(n))}
        if not files:
            raise DatasetFormatError(d, "no im_<t>.jpg frames")
        if sorted(files) != list(range(len(files))):
            gap = next(i for i in range(len(files) + 1) if i not in files)
            raise DatasetFormatError(
                d / f"im_{gap}.jpg", "missing frame (frames must be im_0 … im_T without gaps)"
            )
        images[cam] = stack_frames([read_jpeg(files[i]) for i in range(len(files))], d)
    n_img = {c: len(v) for c, v in images.items()}
    if len(set(n_img.values())) > 1:
        raise DatasetFormatError(traj, f"mismatched frame counts between cameras: {n_img}")
    n = next(iter(n_img.values())) if n_img else len(state)
    if len(raw) == 0:
        raise DatasetFormatError(pol_p, "trajectory has no actions")
    if len(state) != n:
        raise DatasetFormatError(
            obs_p,
            f"mismatched lengths: full_state has {len(state)} steps but {cams[0] if cams else 'images'} has {n} frames",
        )
    if len(raw) != n - 1:
        raise DatasetFormatError(
            pol_p,
            f"mismatched lengths: {len(raw)} actions for {n} frames (expected {n - 1}: one frame more than actions)",
        )
    frame_id = np.arange(n, dtype=np.int64)
    date = dated_folder_date(traj)
    if date is not None and date < LATENCY_FIX_BEFORE and n > 2:
        # bridgedata_raw_to_numpy.py: the camera lagged one step, pair action[t] with frame t+1.
        images = {c: v[1:] for c, v in images.items()}
        state, raw, frame_id, n = state[1:], raw[:-1], frame_id[1:], n - 1
        counts["latency_shifted"] = 1
    acts, raw_p = relabel_actions(state, raw, n)
    lang_p = traj / "lang.txt"
    instr = parse_lang(lang_p.read_text(encoding="utf-8", errors="replace")) if lang_p.is_file() else []
    task = task_from_path(traj)
    frames = {S.ACTIONS: acts, S.RAW_ACTIONS: raw_p, S.STATE: state.astype(np.float32), S.FRAME_ID: frame_id}
    piece = Piece(
        frames,
        prepare_cameras(images, opts),
        new_episode=True,
        source=str(traj),
        lang=lang_windows(instr, task, n, opts, counts),
    )
    return Block([piece], info={"counts": counts})


# ---------------------------------------------------------------------------------- numpy
def find_numpy_files(root: Path) -> list[Path]:
    if root.is_file():
        return [root]
    return sorted((p for p in root.rglob("*.npy") if p.is_file()), key=_natural_key)


def numpy_cameras(traj: dict[str, Any]) -> list[str]:
    obs = traj.get("observations") or [{}]
    return sorted((k for k in obs[0] if CAM_RE.match(k)), key=lambda s: int(s[6:]))


def load_numpy_file(path: Path) -> list[dict[str, Any]]:
    data = load_npy(path)
    trajs = list(data) if isinstance(data, (list, np.ndarray)) else None
    if trajs is None or not all(isinstance(t, dict) for t in trajs):
        raise DatasetFormatError(
            path, "expected a list of trajectory dicts (bridgedata_raw_to_numpy.py out.npy)"
        )
    return trajs


def _numpy_trajectory(
    t: dict[str, Any], src: str, cams: list[str], opts: BridgeOptions, task: str, counts: dict[str, int]
) -> Piece:
    for k in ("observations", "next_observations", "actions"):
        if k not in t:
            raise DatasetFormatError(src, f"missing key {k!r}")
    obs, nxt = list(t["observations"]), list(t["next_observations"])
    n_act = len(t["actions"])
    if n_act == 0:
        raise DatasetFormatError(src, "trajectory has no actions")
    if not (len(obs) == len(nxt) == n_act):
        raise DatasetFormatError(
            src, f"mismatched lengths: {len(obs)} observations, {len(nxt)} next_observations, {n_act} actions"
        )
    steps = [*obs, nxt[-1]]  # frames 0..L: next_observations[t] is observations[t + 1]
    if not all(isinstance(s, dict) for s in steps):
        raise DatasetFormatError(src, "observations must be dicts of images<k> / state")
    try:
        state = _as_rows([s["state"] for s in steps], Path(src), "observations state")
        images = {c: stack_frames([np.asarray(s[c]) for s in steps], src) for c in cams}
    except KeyError as e:
        raise DatasetFormatError(src, f"an observation has no {e.args[0]!r} entry") from None
    for c, v in images.items():
        if v.dtype != np.uint8 or v.ndim != 4 or v.shape[3] != 3:
            raise DatasetFormatError(
                src, f"{c} must be uint8 (H, W, 3) per step, got {v.dtype} {v.shape[1:]}"
            )
    raw = _as_rows(list(t["actions"]), Path(src), "actions")
    n = n_act + 1
    acts, raw_p = relabel_actions(state, raw, n)
    lang = t.get("language") or []
    instr = [str(s).strip() for s in (lang if isinstance(lang, (list, tuple, np.ndarray)) else [lang])]
    frames = {
        S.ACTIONS: acts,
        S.RAW_ACTIONS: raw_p,
        S.STATE: state.astype(np.float32),
        S.FRAME_ID: np.arange(n, dtype=np.int64),
    }
    return Piece(
        frames,
        prepare_cameras(images, opts),
        new_episode=True,
        source=src,
        lang=lang_windows(instr, task, n, opts, counts),
    )


def read_numpy_file(path: Path, cams: list[str], opts: BridgeOptions) -> Block:
    """One out.npy → one episode per trajectory; a bad trajectory is skipped alone with --skip-bad."""
    counts: dict[str, int] = {}
    pieces, skipped = [], []
    task = task_from_path(path)
    for i, t in enumerate(load_numpy_file(path)):
        src = f"{path}[{i}]"
        try:
            pieces.append(_numpy_trajectory(t, src, cams, opts, task, counts))
        except DatasetFormatError as e:
            if not opts.skip_bad:
                raise
            skipped.append((e.path, e.problem))
    return Block(pieces, skipped=skipped, info={"counts": counts})


# ---------------------------------------------------------------------------------- driver
def detect_format(root: Path) -> str:
    """raw | numpy | rlds from what the folder holds (first match in a top-down walk, so huge
    raw trees are not listed in full); DatasetFormatError if none fits."""
    if not root.exists():
        raise DatasetFormatError(root, "not found")
    if root.is_file():
        if root.suffix == ".npy":
            return "numpy"
        if ".tfrecord" in root.name:
            return "rlds"
        raise DatasetFormatError(root, "not a Bridge dataset file (expected out.npy or a .tfrecord shard)")
    if not any(root.iterdir()):
        raise DatasetFormatError(root, "empty folder")
    if (root / "dataset_info.json").is_file() or (root / "features.json").is_file():
        return "rlds"
    for _dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        if any(".tfrecord" in f for f in filenames):
            return "rlds"
        if "obs_dict.pkl" in filenames or "policy_out.pkl" in filenames or "images0" in dirnames:
            return "raw"
        if any(f.endswith(".npy") for f in filenames):
            return "numpy"
    raise DatasetFormatError(
        root,
        "not a Bridge dataset: no traj folders (images0/, obs_dict.pkl), out.npy files or TFRecord shards found",
    )


def ingest_bridge(src: str | Path, opts: BridgeOptions, progress: Progress | None = None) -> IngestSummary:
    root = Path(src)
    if not root.exists():
        raise DatasetFormatError(root, "not found")
    fmt = opts.format or detect_format(root)
    summary = IngestSummary(out=str(opts.out), source_format=f"bridge-{fmt}")
    items: list[Any]
    scan_skipped: list[tuple[str, str]] = []
    frames_of: Any = None
    total = None
    if fmt == "raw":
        trajs = find_raw_trajectories(root) if root.is_dir() else []
        if not trajs:
            raise DatasetFormatError(
                root, "no raw Bridge trajectories (traj folders with images0/, obs_dict.pkl, policy_out.pkl)"
            )
        cams = _choose_raw_cameras(trajs, opts, summary)
        items = [str(t) for t in trajs]
        n_frames = {str(t): _count_jpegs(t / cams[0]) for t in trajs}
        total = sum(n_frames.values())
        frames_of = n_frames.__getitem__

        def read(item: Any) -> Block:
            return read_raw_trajectory(Path(item), cams, opts)

    elif fmt == "numpy":
        files = find_numpy_files(root)
        if opts.split not in (None, "all"):
            files = [p for p in files if p.parent.name == opts.split]
        if not files:
            raise DatasetFormatError(
                root, f"no out.npy files{f' in {opts.split}/ folders' if opts.split else ''}"
            )
        first = load_numpy_file(files[0])
        if not first:
            raise DatasetFormatError(files[0], "holds no trajectories")
        cams = list(opts.cameras) if opts.cameras is not None else numpy_cameras(first[0])
        if not cams:
            raise DatasetFormatError(files[0], "trajectory 0 has no images<k> observations")
        items = [str(p) for p in files]

        def read(item: Any) -> Block:
            return read_numpy_file(Path(item), cams, opts)

    else:
        shards = rlds.find_shards(root, opts.split)
        if not shards:
            raise DatasetFormatError(
                root, f"no TFRecord shards{f' of split {opts.split!r}' if opts.split else ''}"
            )
        info = rlds.read_dataset_info(root)
        if info:
            summary.notes.append(f"TFDS dataset {info.get('name', '?')} {info.get('version', '')}".strip())
        items = []
        for p in shards:
            try:
                recs = scan_tfrecord(p)
            except DatasetFormatError as e:
                if not opts.skip_bad:
                    raise
                scan_skipped.append((e.path, e.problem))
                continue
            items.extend((str(p), off, ln, i) for i, (off, ln) in enumerate(recs))

        def read(item: Any) -> Block:
            return rlds.read_rlds_record(item, opts)

    writer = DatasetWriter(
        opts.out,
        source_format=f"bridge-{fmt}",
        fps=FPS,
        action_space=ACTION_SPACE,
        options={
            "src": str(root.resolve()),
            "fmt": fmt,
            "cams": opts.cameras,
            "resize": opts.resize,
            "ifp": opts.instruction_from_path,
            "para": opts.all_paraphrases,
            "split": opts.split,
        },
        **opts.writer_kwargs(),
    )
    counts = run_with_counts(items, read, writer, opts, summary, progress, total, frames_of)
    summary.skipped.extend(scan_skipped)  # shards that failed the framing scan (found again on resume)
    path = finalize_with_counts(writer, summary, counts)
    return finish_summary(summary, path)


def _count_jpegs(d: Path) -> int:
    try:
        return sum(1 for n in os.listdir(d) if IM_RE.match(n))
    except OSError:
        return 0


def _choose_raw_cameras(trajs: list[Path], opts: BridgeOptions, summary: IngestSummary) -> list[str]:
    """--cameras, else the cameras every trajectory has (setups differ; the rest are noted)."""
    if opts.cameras is not None:
        return list(opts.cameras)
    sets = [set(raw_cameras(t)) for t in trajs]
    common = set.intersection(*sets) if sets else set()
    dropped = sorted(set.union(*sets) - common) if sets else []
    if dropped:
        summary.notes.append(
            f"camera(s) {', '.join(dropped)} are missing in some trajectories and were not kept (pass --cameras to require them)"
        )
    if not common:
        raise DatasetFormatError(trajs[0], "no images<k> camera folder is shared by all trajectories")
    return sorted(common, key=lambda s: int(s[6:]))
