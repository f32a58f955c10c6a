"""Training goals seen through the planner's VAE (`dataset.goal_recon` of `gevrm train policy`).

With planner goals the policy never sees a real goal frame: it sees the VAE's decoding of a generated
clip. A policy trained only on real frames reads a small VAE's blurred goals poorly (bench/README.md
§2.13 has the closed-loop measurement), so a fraction of the training goals are replaced by the VAE's
encode → decode of a clip ending on the goal: the clip the planner would have generated, at the
planner's frame spacing, with the goal as its last frame (``goal_select: final``).

The reconstructions are computed once before training (one per distinct goal frame), so this needs
goals that repeat: ``goal.mode: last`` (one goal per language window or episode).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from gevrm_cli.data.loader import WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import clip_rows, vae_roundtrip
from gevrm_cli.policies.gevrm.factory import load_video_vae
from gevrm_cli.progress import Progress, ensure


@dataclasses.dataclass
class GoalReconConfig:
    """Which VAE reconstructs the training goals, and how often a sample gets the reconstruction."""

    vae: str | None = None
    """A `gevrm train vae` or `gevrm train planner` checkpoint (its VAE); None: real goal frames only."""
    prob: float = 0.5
    """Fraction of samples whose goal is the reconstruction (the rest keep the real frame, which
    oracle goals show at evaluation)."""
    frames: int = 17
    """Frames of the reconstructed clip, ending on the goal (the closed loop's goal_frames)."""
    interval: int = 4
    """Control steps between the clip's frames (the planner recipe's clips.frame_interval)."""
    batch_size: int = 8
    """Clips per VAE call while precomputing."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ConfigError("dataset.goal_recon.prob", self.prob, "must be in [0, 1]")
        if self.frames < 1 or self.interval < 1 or self.batch_size < 1:
            raise ConfigError(
                "dataset.goal_recon", (self.frames, self.interval, self.batch_size),
                "frames, interval and batch_size must be >= 1",
            )  # fmt: skip


def goal_rows(windows: WindowDataset, vae: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distinct goal rows of ``windows``, the first row of each one's language window or episode).
    Needs goal.mode=last: other modes draw goals from every frame, too many to reconstruct ahead."""
    g = windows.goal
    if g is None or g.mode != "last":
        raise ConfigError(
            "dataset.goal_recon.vae", vae,
            f"reconstructed goals need dataset.goal.mode=last (got {g.mode if g else None})",
        )  # fmt: skip
    found: dict[int, int] = {}
    for i in range(len(windows)):
        li, ep = int(windows.row_lang[i]), int(windows.row_ep[i])
        lang = windows.lang_only and li >= 0
        found.setdefault(windows.goal_row(i), int(windows.lang_start[li] if lang else windows.ep_start[ep]))
    rows = np.array(sorted(found), dtype=np.int64)
    return rows, np.array([found[int(r)] for r in rows], dtype=np.int64)


def reconstruct_goals(
    path: str | Path,
    camera: str,
    goals: np.ndarray,
    firsts: np.ndarray,
    size: int,
    cfg: GoalReconConfig,
    progress: Progress | None = None,
) -> np.ndarray:
    """uint8 (N, 3, size, size): the VAE's reconstruction of goal frame ``goals[i]`` of ``path``,
    decoded as the last frame of the clip :func:`clip_rows` (``firsts[i]``: its earliest row)."""
    if cfg.vae is None:
        raise ConfigError("dataset.goal_recon.vae", None, "no VAE checkpoint to reconstruct goals with")
    vae = load_video_vae(cfg.vae)
    progress = ensure(progress)
    progress.start(len(goals), "goals through the VAE")
    out = np.zeros((len(goals), 3, size, size), np.uint8)
    with GevrmFile(path) as f:
        ds = f.open_camera(camera)
        for lo in range(0, len(goals), cfg.batch_size):
            clips = []
            for g, first in zip(goals[lo : lo + cfg.batch_size], firsts[lo : lo + cfg.batch_size]):
                rows = clip_rows(int(g), int(first), cfg.frames, cfg.interval)
                a = int(rows[0])
                chw = f.read_chw(ds, a, int(g) + 1, 1, (size, size))  # (T, 3, S, S)
                clips.append(chw[rows - a].transpose(0, 2, 3, 1))  # (frames, S, S, 3)
            rec = vae_roundtrip(vae, torch.from_numpy(np.stack(clips)))  # (B, T, S, S, 3)
            out[lo : lo + len(clips)] = rec[:, -1].permute(0, 3, 1, 2).numpy()
            progress.advance(len(clips))
    return out


__all__ = ["GoalReconConfig", "goal_rows", "reconstruct_goals"]
