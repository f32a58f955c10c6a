"""Training goals the planner itself generates (`dataset.goal_plan` of `gevrm train policy`).

In GEVRM's closed loop the policy never sees a real goal frame: every ``replan_every`` steps of a
subtask the planner turns the last ``condition_frames`` observations and the instruction into a
clip, and with ``goal_select: final`` the policy tracks its last frame until the next plan. A policy
trained only on the subtask's real last frame reads those goals poorly (README "What caps GEVRM's
goals"), so a fraction of the training goals are replaced by exactly what the loop would show at
that frame: the plan made at the window's latest replan point, from the same condition frames
(history padded with the window's first frame, as the agent pads it after a reset), the window's
instruction and the planner's sampler. Plans are generated once before training (one per window
and replan point) with seeds fixed by ``seed``, so a run and its resume see the same goals.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from gevrm_cli.data.loader import WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import clip_rows
from gevrm_cli.policies.gevrm.networks import preprocess_images
from gevrm_cli.progress import Progress, ensure


@dataclasses.dataclass
class GoalPlanConfig:
    """Which planner makes the training goals, how often a sample gets one, and the closed loop's
    planning settings they must match (``policy:`` block of the eval recipe)."""

    planner: str | None = None
    """A `gevrm train planner` checkpoint; None: no planned goals."""
    prob: float = 0.5
    """Fraction of samples whose goal is the plan's last frame (the rest keep the real goal frame,
    which oracle goals show at evaluation)."""
    replan_every: int = 20
    """Control steps between plans (the closed loop's replan_every, L_test = 20)."""
    condition_frames: int = 5
    """Observed frames each plan starts from (the closed loop's condition_frames)."""
    goal_frames: int = 17
    """Frames of each plan; its last one is the goal (the closed loop's goal_frames, goal_select: final)."""
    steps: int | None = None
    """Sampler steps (None: the planner recipe's flow.num_sampling_steps, as the closed loop uses)."""
    cfg_scale: float | None = None
    """Text guidance (None: the planner recipe's)."""
    batch_size: int = 16
    """Plans per planner call while precomputing."""
    seed: int = 0
    """Seeds the sampler of plan i with seed * 1_000_003 + i."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ConfigError("dataset.goal_plan.prob", self.prob, "must be in [0, 1]")
        for name in ("replan_every", "condition_frames", "goal_frames", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dataset.goal_plan.{name}", getattr(self, name), "must be >= 1")
        if self.goal_frames <= self.condition_frames:
            raise ConfigError(
                "dataset.goal_plan.goal_frames", self.goal_frames,
                f"must exceed condition_frames ({self.condition_frames})",
            )  # fmt: skip


def plan_points(windows: WindowDataset, replan_every: int) -> np.ndarray:
    """(N, 2) int64 distinct (language window, replan index k) of the samples of ``windows``: the plan
    that the closed loop makes at step k * replan_every of that subtask. Needs lang_only windows
    (a plan needs the window's instruction and the subtask's first frame)."""
    if not windows.lang_only:
        raise ConfigError("dataset.goal_plan.planner", None, "planned goals need dataset.lang_only=true")
    lang = np.asarray(windows.row_lang, dtype=np.int64)
    k = (np.asarray(windows.rows, dtype=np.int64) - np.asarray(windows.lang_start)[lang]) // replan_every
    return np.unique(np.stack([lang, k], axis=1), axis=0)


def condition_rows(start: int, k: int, cfg: GoalPlanConfig, stride: int) -> np.ndarray:
    """Rows of the condition frames of plan k of the window starting at ``start``: the agent's history
    at step k * replan_every, every ``stride``-th frame, padded with the window's first frame."""
    return clip_rows(start + k * cfg.replan_every, start, cfg.condition_frames, stride).astype(np.int64)


def generate_plan_goals(
    path: str,
    camera: str,
    windows: WindowDataset,
    size: int,
    cfg: GoalPlanConfig,
    progress: Progress | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 2) from :func:`plan_points`, uint8 (N, 3, size, size) goals: each plan's last frame)."""
    from gevrm_cli.policies.gevrm.factory import load_planner, planner_clips

    if cfg.planner is None:
        raise ConfigError("dataset.goal_plan.planner", None, "no planner checkpoint to plan goals with")
    planner_size, stride = planner_clips(cfg.planner)
    planner = load_planner(cfg.planner)
    psize = planner_size or size
    points = plan_points(windows, cfg.replan_every)
    out = np.zeros((len(points), 3, size, size), np.uint8)
    progress = ensure(progress)
    progress.start(len(points), "training goals from the planner")
    with GevrmFile(path) as f:
        ds = f.open_camera(camera)
        for lo in range(0, len(points), cfg.batch_size):
            conds, texts, gens = [], [], []
            for j, (li, k) in enumerate(points[lo : lo + cfg.batch_size], start=lo):
                start = int(windows.lang_start[li])
                rows = condition_rows(start, int(k), cfg, stride)
                a = int(rows[0])
                chw = f.read_chw(ds, a, int(rows[-1]) + 1, 1, (psize, psize))  # (T, 3, S, S)
                conds.append(chw[rows - a].transpose(0, 2, 3, 1))  # (Tc, S, S, 3)
                texts.append(str(windows.lang_ann[li]))
                gens.append(torch.Generator().manual_seed(cfg.seed * 1_000_003 + j))
            with torch.no_grad():
                last = planner.generate(
                    torch.from_numpy(np.stack(conds)), texts, cfg.goal_frames, steps=cfg.steps,
                    cfg_scale=cfg.cfg_scale, generator=gens, frames=[cfg.goal_frames - 1],
                )[:, 0]  # (B, S, S, 3) uint8  # fmt: skip
            goals = preprocess_images(last, size)  # (B, 3, size, size) in [0, 1], as the agent resizes
            out[lo : lo + len(conds)] = (goals * 255).round().to(torch.uint8).numpy()
            progress.advance(len(conds))
    return points, out


__all__ = ["GoalPlanConfig", "condition_rows", "generate_plan_goals", "plan_points"]
