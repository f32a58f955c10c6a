"""RLDS/TFDS ``bridge_dataset`` 1.0.0 shards → gevrm episodes (one episode per TFRecord record).

    shards = find_shards(Path("bridge_dataset/1.0.0"), "train")
    block = read_rlds_record((str(shards[0]), offset, length, 0), BridgeOptions(out="b.h5"))

The container (TFRecord framing, ``tf.train.Example`` decoding) is tfrecord.py; this module maps the
feature names of ``kpertsch/bridge_rlds_builder`` (docs/bridge_policy.md §1.3) to the arrays of one episode
and relabels its actions exactly as the raw and numpy readers do (bridge_common.py).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.ingest.bridge_common import BridgeOptions, lang_windows, relabel_actions, task_from_path
from gevrm_cli.data.ingest.common import Block, Piece, prepare_cameras
from gevrm_cli.data.ingest.episodic import decode_jpeg_bytes, stack_frames
from gevrm_cli.data.ingest.tfrecord import Feature, parse_example, read_record
from gevrm_cli.data.stats import all_zero
from gevrm_cli.errors import DatasetFormatError

# --------------------------------------------------------------------------------------------
# bridge_dataset 1.0.0 (kpertsch/bridge_rlds_builder), one episode per record

SHARD_RE = re.compile(r"^(?P<name>.+)-(?P<split>[^-]+)\.tfrecord-(?P<i>\d{5})-of-(?P<n>\d{5})$")
RLDS_IMAGES = ("image_0", "image_1", "image_2", "image_3")  # → cameras images0..images3


def find_shards(root: Path, split: str | None) -> list[Path]:
    """TFRecord shards of a TFDS folder (``bridge_dataset/1.0.0``), in split then shard order."""
    files = (
        [root]
        if root.is_file()
        else sorted(p for p in root.rglob("*") if p.is_file() and ".tfrecord" in p.name)
    )
    keyed = []
    for p in files:
        m = SHARD_RE.match(p.name)
        s = m.group("split") if m else ""
        if split not in (None, "all") and s != split:
            continue
        keyed.append(((s != "train", s, str(p.parent), m.group("i") if m else p.name), p))
    return [p for _, p in sorted(keyed)]


def read_dataset_info(root: Path) -> dict[str, Any]:
    """``dataset_info.json`` (name, version, shard lengths) if present; checked to be JSON."""
    p = root / "dataset_info.json"
    if not root.is_dir() or not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetFormatError(p, f"not valid JSON: {e}") from None


def decode_bridge_example(feats: dict[str, Feature], source: str) -> dict[str, Any]:
    """The arrays of one ``bridge_dataset`` episode: JPEG bytes per camera, state (T, 7), raw
    action (T, 7), instruction, file_path. Raises DatasetFormatError naming ``source``."""

    def need(key: str, kind: str) -> Feature:
        f = feats.get(key)
        if f is None:
            raise DatasetFormatError(source, f"missing feature {key!r} (not a bridge_dataset 1.0.0 episode?)")
        if f.kind != kind and len(f):
            raise DatasetFormatError(source, f"feature {key!r} is a {f.kind}_list, expected {kind}_list")
        return f

    action = np.asarray(need("steps/action", "float").value, np.float32)
    state = np.asarray(need("steps/observation/state", "float").value, np.float32)
    if len(action) % 7 or len(state) % 7:
        raise DatasetFormatError(
            source,
            f"steps/action ({len(action)} values) or steps/observation/state ({len(state)}) is not a multiple of 7",
        )
    t = len(action) // 7
    if t == 0:
        raise DatasetFormatError(source, "episode has no steps")
    if len(state) != len(action):
        raise DatasetFormatError(source, f"mismatched lengths: {t} actions but {len(state) // 7} states")
    images: dict[str, list[bytes]] = {}
    for k in RLDS_IMAGES:
        f = feats.get(f"steps/observation/{k}")
        if f is None:
            continue
        if len(f) != t:
            raise DatasetFormatError(
                source, f"mismatched lengths: steps/observation/{k} has {len(f)} images for {t} actions"
            )
        images["images" + k[-1]] = list(f.value)
    if not images:
        raise DatasetFormatError(source, "no steps/observation/image_N features")
    instr = feats.get("steps/language_instruction")
    texts = [
        b.decode("utf-8", "replace")
        for b in (instr.value if instr is not None and instr.kind == "bytes" else [])
    ]
    fp = feats.get("episode_metadata/file_path")
    return {
        "images": images,
        "state": state.reshape(t, 7),
        "action": action.reshape(t, 7),
        "instruction": texts[0].strip() if texts else "",
        "file_path": fp.value[0].decode("utf-8", "replace")
        if fp is not None and fp.kind == "bytes" and fp.value
        else "",
    }


def _decode_steps(blobs: list[bytes], source: str) -> list[np.ndarray]:
    """Each step's JPEG; a step whose bytes repeat the previous step's reuses its frame (dummy
    cameras repeat one black JPEG through the whole episode: one decode, not T)."""
    out: list[np.ndarray] = []
    prev: bytes | None = None
    for j, b in enumerate(blobs):
        if b != prev:
            img = decode_jpeg_bytes(b, f"{source} step {j}")
            prev = b
        out.append(img)
    return out


def read_rlds_record(item: tuple[str, int, int, int], opts: BridgeOptions) -> Block:
    """One TFRecord record (one ``bridge_dataset`` episode, T steps) → one gevrm episode of T rows."""
    path, offset, length, index = item
    src = f"{path}@{offset}"
    try:
        feats, _ = parse_example(read_record(path, offset, length))
    except ValueError as e:
        raise DatasetFormatError(src, str(e)) from None
    ep = decode_bridge_example(feats, src)
    counts: dict[str, int] = {}
    images = {}
    for cam, blobs in ep["images"].items():
        if opts.cameras is not None and cam not in opts.cameras:
            continue
        images[cam] = stack_frames(_decode_steps(blobs, f"{src} {cam}"), src)
        if all_zero(images[cam]):  # builder bug: has_image_* is always False; dummies are all-zero
            counts[f"dummy_{cam}"] = 1
    n = len(ep["state"])
    acts, raw = relabel_actions(ep["state"], ep["action"], n)
    frames = {
        S.ACTIONS: acts,
        S.RAW_ACTIONS: raw,
        S.STATE: ep["state"],
        S.FRAME_ID: np.arange(n, dtype=np.int64),
    }
    task = task_from_path(Path(ep["file_path"])) if ep["file_path"] else ""
    windows = lang_windows([ep["instruction"]], task, n, opts, counts)
    piece = Piece(
        frames,
        prepare_cameras(images, opts),
        new_episode=True,
        source=f"{Path(path).name}:{index}",
        lang=windows,
    )
    return Block([piece], info={"counts": counts})
