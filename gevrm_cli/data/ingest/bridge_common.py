"""What every Bridge reader shares (raw and numpy in bridge.py, RLDS in rlds.py): the options,
jaxrl_m's action relabelling and the language windows, so the three formats give the same episode.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gevrm_cli.data.ingest.common import IngestOptions
from gevrm_cli.errors import ConfigError

BRIDGE_FORMATS = ("raw", "numpy", "rlds")
DATE_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2})_\d{2}-\d{2}-\d{2}$")


@dataclass
class BridgeOptions(IngestOptions):
    format: str | None = None
    """raw|numpy|rlds; None detects it from the folder."""
    instruction_from_path: bool = False
    """A trajectory without an instruction gets one from its task folder name (drawer_pnp → 'drawer pnp')."""
    all_paraphrases: bool = False
    """One language window per lang.txt line instead of only the first."""
    split: str | None = None
    """RLDS: only shards of this split; numpy: only ``<split>/out.npy`` files (train, val); None = all."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cameras is not None:  # accept RLDS spellings (image_0) for the gevrm names (images0)
            self.cameras = tuple(re.sub(r"^image_(\d+)$", r"images\1", c) for c in self.cameras)
        if self.format is not None and self.format not in BRIDGE_FORMATS:
            raise ConfigError("--format", self.format, f"must be one of {', '.join(BRIDGE_FORMATS)}")


# ---------------------------------------------------------------------------------- actions
def binarize_gripper(g: np.ndarray) -> np.ndarray:
    """jaxrl_m ``_binarize_gripper_actions``: > 0.95 → 1, < 0.05 → 0; each in-between value takes
    the next decided value (backward scan); trailing in-between values keep the raw last one."""
    g = np.asarray(g, dtype=np.float64)
    out = np.empty_like(g)
    carry = float(g[-1]) if len(g) else 0.0
    for i in range(len(g) - 1, -1, -1):
        if g[i] > 0.95:
            carry = 1.0
        elif g[i] < 0.05:
            carry = 0.0
        out[i] = carry
    return out


def relabel_actions(state: np.ndarray, raw: np.ndarray, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Relabelled ``actions`` and padded ``raw_actions``, both (n_rows, 7) float32.

    ``state`` has n_rows rows (one per stored frame); ``raw`` has n_rows - 1 (raw/numpy: the final
    frame has no action) or n_rows (RLDS) commanded actions. Row t uses state[t+1] - state[t]."""
    state = np.asarray(state, np.float64)
    raw = np.asarray(raw, np.float64)
    grip = binarize_gripper(raw[:, 6])
    acts = np.zeros((n_rows, 7), np.float64)
    acts[: n_rows - 1, :6] = state[1:n_rows, :6] - state[: n_rows - 1, :6]
    acts[: len(grip), 6] = grip
    acts[len(grip) :, 6] = grip[-1]
    raw_p = np.zeros((n_rows, 7), np.float64)
    raw_p[: len(raw)] = raw
    raw_p[len(raw) :, 6] = raw[-1, 6]  # hold: zero motion, same gripper command
    return acts.astype(np.float32), raw_p.astype(np.float32)


# ---------------------------------------------------------------------------------- language
def task_from_path(path: Path) -> str:
    """The task folder of a raw trajectory or numpy file: the folder above the numeric group
    folder (``.../drawer_pnp/01/2023-04-19_09-18-15/raw/traj_group0/traj0`` → drawer_pnp)."""
    parts = list(path.parts)
    for i in range(len(parts) - 1, -1, -1):
        if DATE_RE.match(parts[i]) or parts[i] in ("train", "val"):
            j = i - 1
            while j > 0 and parts[j].isdigit():
                j -= 1
            return parts[j] if j >= 0 else ""
    return path.parent.name


def lang_windows(
    instructions: list[str], task: str, n: int, opts: BridgeOptions, counts: dict[str, int]
) -> list[tuple[int, int, str, str]]:
    """One window over the whole trajectory (or one per paraphrase with --all-paraphrases)."""
    lines = [s for s in instructions if s.strip()]
    if not lines:
        if opts.instruction_from_path and task:
            lines = [task.replace("_", " ").strip()]
            counts["instructions_from_path"] = counts.get("instructions_from_path", 0) + 1
        else:
            lines = [""]
    if not opts.all_paraphrases:
        lines = lines[:1]
    return [(0, n, ann, task) for ann in lines]
