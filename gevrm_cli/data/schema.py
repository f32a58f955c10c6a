"""The one place that knows the HDF5 names. Documented for users in datasets/README.md.

Layout (format ``gevrm-dataset``, version 1): every frame of every episode concatenated along
one time axis, with episode and language-window index arrays — no group per frame or episode.

    /                      attrs: format, format_version, source_format, fps, action_space (JSON),
                                  created_by, created_at, gevrm_version, stats (JSON), scene_names (JSON)
    /frames/<key>          (N, ...) low-dim per-frame arrays: actions, rel_actions, robot_obs,
                           scene_obs, state, frame_id (int64, id in the source), episode (int32),
                           scene_id (uint8, index into scene_names)
    /cameras/<name>        (N, H, W, 3) uint8 (lossless codecs) or (N,) vlen uint8 JPEG bytes;
                           attrs: codec, quality, height, width
    /episodes/start|length (E,) int64 rows into /frames; /episodes/source (E,) str; /episodes/scene_id
    /lang/episode|start|end (L,) int64 rows, end exclusive; /lang/ann, /lang/task (L,) str
    /lang/emb/<name>       (L, D) float32 optional text embeddings
    /meta/<name>           verbatim source files (statistics.yaml, merged_config.yaml, ...) as str
"""

from __future__ import annotations

import math

FORMAT = "gevrm-dataset"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)

# Generated-goals files (gevrm generate → gevrm metrics / gevrm viz goals).
GENERATED_FORMAT = "gevrm-generated"
GENERATED_VERSION = 1
GEN_GENERATED = "generated"
GEN_REFERENCE = "reference"
GEN_INSTRUCTION = "instruction"
GEN_TASK = "task"
GEN_EPISODE = "episode"
GEN_START = "start"

FRAMES = "frames"
CAMERAS = "cameras"
EPISODES = "episodes"
LANG = "lang"
META = "meta"

# Per-frame low-dim keys with their meaning (for `gevrm info` and the README).
GRIPPER_CONVENTION = "gripper"
"""``action_space`` key: ``{action_key: {"index", "open", "closed", "threshold"}}``, the values a
gripper column takes and where binarisation splits them (absent: unknown, so never binarised)."""


def gripper_convention(index: int, open_value: float, closed_value: float) -> dict[str, float | int]:
    """One action key's gripper convention; the threshold is the midpoint."""
    return {
        "index": int(index),
        "open": float(open_value),
        "closed": float(closed_value),
        "threshold": (float(open_value) + float(closed_value)) / 2,
    }


ACTIONS = "actions"  # absolute action (CALVIN: TCP target xyz, euler xyz, gripper ±1)
REL_ACTIONS = "rel_actions"  # CALVIN relative action in [-1, 1]: Δpos/0.02 m, Δeuler/0.05 rad, gripper
ROBOT_OBS = "robot_obs"
SCENE_OBS = "scene_obs"
STATE = "state"  # Bridge/teleop proprio state
RAW_ACTIONS = "raw_actions"  # Bridge: the commanded actions as recorded, before relabelling
FRAME_ID = "frame_id"
EPISODE = "episode"
SCENE_ID = "scene_id"
TIMESTAMP = "timestamp"

INDEX_KEYS = (FRAME_ID, EPISODE, SCENE_ID, TIMESTAMP)

# Camera name conventions per source.
CALVIN_CAMERAS = ("rgb_static", "rgb_gripper")
CALVIN_DEPTH = ("depth_static", "depth_gripper")
BRIDGE_CAMERAS = ("images0", "images1", "images2", "images3")

# Codecs: lossless HDF5 filters, or per-frame JPEG bytes.
LOSSLESS_CODECS = ("none", "gzip", "lzf", "zstd", "lz4")
CODECS = (*LOSSLESS_CODECS, "jpeg", "png")

LANG_FIELDS = ("episode", "start", "end", "ann", "task")

# Defaults chosen with bench/bench_loader.py. Blosc-LZ4 decodes 16-frame windows within ~1.5x of
# uncompressed storage at ~0.9x the size; zstd is ~30 % smaller but decodes 3x slower.
DEFAULT_CODEC = "lz4"
DEFAULT_WINDOW = 16  # frames per training window the chunking is tuned for (planner clips, bench)


def chunk_frames_for_window(window: int) -> int:
    """Frames per camera chunk for reads of ``window`` consecutive frames: a random window touches
    about window/c + 1 chunks and decodes window + c - 1 frames, so per-chunk overhead falls and
    wasted decoding grows with c; the sum is smallest near c = sqrt(window) (rounded to a power of
    two: 16 → 4, 1 → 1, 64 → 8)."""
    if window < 1:
        raise ValueError("window must be >= 1")
    return 1 << round(math.log2(window) / 2)


DEFAULT_CHUNK_FRAMES = chunk_frames_for_window(DEFAULT_WINDOW)
