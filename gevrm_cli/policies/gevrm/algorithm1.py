"""Config-time checks of GEVRM's closed loop (paper §4.3, Algorithm 1), shared by the agent and eval.

Units: ``goal_frames`` and ``condition_frames`` are PIXEL frames of the planner's clip (condition
frames included in ``goal_frames``); ``replan_every`` is control steps; ``goal_offset`` is frames
ahead of the local step. The planner's training masks count LATENT frames (Open-Sora VAE: 1 + 4k
pixel frames -> 1 + k latents per 17-frame chunk), so :func:`check_planner_condition` converts.

Within one plan, local step l (0 .. replan_every - 1) tracks generated future frame l + goal_offset;
all of them exist only when ``goal_frames - condition_frames >= replan_every + goal_offset``.
Otherwise the goal index clamps at the last frame, at or behind the present (17-frame plans with
5 condition frames and re-planning every 20 steps clamp for 40 % of the steps).

    validate_algorithm1(goal_frames=51, condition_frames=5, replan_every=20, goal_offset=0)
    check_planner_condition(planner.cfg, condition_frames=5, goal_frames=51)
"""

from __future__ import annotations

from typing import Any

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.masks import MIN_CONDITION_RATE, MaskGenerator
from gevrm_cli.models.vae3d import check_frame_count

PAPER_GOAL_FRAMES = 51
"""Pixel frames per plan in the paper (15 latent frames)."""
PAPER_CONDITION_FRAMES = 5
"""Pixel frames of history given to the planner (condition_frame_length 5 = 2 latent frames)."""
PAPER_REPLAN_EVERY = 20
"""L_test: control steps between plans (fixed_interval_number 20)."""

FRAME_UNIT = "pixel frames"
LATENT_UNIT = "latent frames"


def parse_goal_select(text: str) -> tuple[str, int]:
    """``next`` | ``hold`` | ``final`` | ``offset:k`` → (kind, k)."""
    if text in ("next", "hold", "final"):
        return text, 0
    kind, _, k = text.partition(":")
    if kind == "offset" and k.isdigit() and int(k) >= 1:
        return "offset", int(k)
    raise ValueError(f"goal_select={text!r}: expected next, hold, final or offset:k with k >= 1")


def steps_needed(goal_select: str, replan_every: int, goal_offset: int = 0) -> int:
    """Control steps past the plan's start that the goals of one re-plan interval reach: ``next``
    tracks step l + 1 + goal_offset for l < replan_every, ``offset:k`` step l + k, ``hold`` the
    interval's end, ``final`` only the plan's last frame."""
    select, k = parse_goal_select(goal_select)
    return {"next": replan_every + goal_offset, "offset": replan_every - 1 + k, "hold": replan_every}.get(
        select, 1
    )


def validate_algorithm1(
    goal_frames: int,
    condition_frames: int,
    replan_every: int,
    goal_offset: int = 0,
    goal_select: str = "next",
    plan_stride: int = 1,
) -> None:
    """Raise a one-line ConfigError unless every goal of a plan is a generated future frame.

    The one check of a plan's length, used by the agent's config (`GevrmPolicyConfig`) and by tests;
    ``plan_stride`` is the planner's frame interval (control steps between generated frames)."""
    if condition_frames < 1:
        raise ConfigError("condition_frames", condition_frames, "must be >= 1 (pixel frames)")
    if replan_every < 1:
        raise ConfigError("replan_every", replan_every, "must be >= 1 (control steps)")
    if goal_offset < 0:
        raise ConfigError("goal_offset", goal_offset, "must be >= 0 (frames ahead)")
    if plan_stride < 1:
        raise ConfigError("plan_stride", plan_stride, "must be >= 1 (control steps per generated frame)")
    future = goal_frames - condition_frames
    need = steps_needed(goal_select, replan_every, goal_offset)
    if future * plan_stride < need:
        per = f" x plan_stride {plan_stride} steps" if plan_stride > 1 else ""
        why = (
            f"replan_every {replan_every} + goal_offset {goal_offset}"
            if parse_goal_select(goal_select)[0] == "next"
            else f"the {need} steps goal_select={goal_select} needs with replan_every {replan_every}"
        )
        raise ConfigError(
            "goal_frames",
            goal_frames,
            f"{goal_frames} - {condition_frames} condition frames = {future} future frames{per} < {why}: "
            f"later steps of each plan would track a clamped goal (raise goal_frames to >= "
            f"{condition_frames + -(-need // plan_stride)}, pixel frames, or lower replan_every)",
        )


def check_planner_condition(
    planner_cfg: Any, condition_frames: int, goal_frames: int, what: str = "condition_frames"
) -> dict[str, Any]:
    """Check that the planner (a ``PlannerConfig``) was trained on this conditioning; describe it.

    Raises a one-line ConfigError when a count is not a legal VAE length, when nothing is left to
    generate, or when "first C latents given" was under ``MIN_CONDITION_RATE`` of the training masks
    at the plan's latent length. Returns the record for configs and results.json (units stated).
    """
    mf = planner_cfg.vae.micro_frame_size
    c_lat = check_frame_count(condition_frames, what, mf)
    t_lat = check_frame_count(goal_frames, "goal_frames", mf)
    if condition_frames >= goal_frames:
        raise ConfigError(what, condition_frames, f"must be smaller than the {goal_frames} frames of a plan")
    rate = MaskGenerator(planner_cfg.masks).prefix_rate(t_lat, c_lat)
    if rate < MIN_CONDITION_RATE:
        raise ConfigError(
            what,
            condition_frames,
            f"{condition_frames} pixel frames = {c_lat} latent frames of {t_lat}: the planner saw this conditioning "
            f"in {rate:.2%} of its training masks (need >= {MIN_CONDITION_RATE:.0%}); retrain with "
            f"planner.masks.condition_latents containing {c_lat} and condition_prefix > 0",
        )
    return conditioning_record(condition_frames, goal_frames, c_lat, t_lat, rate)


def conditioning_record(
    condition_frames: int, goal_frames: int, condition_latents: int, goal_latents: int, rate: float
) -> dict[str, Any]:
    """The planner conditioning as recorded in configs and results.json, every count with its unit."""
    return {
        "condition_frames": int(condition_frames),
        "goal_frames": int(goal_frames),
        "frames_unit": FRAME_UNIT,
        "condition_latents": int(condition_latents),
        "goal_latents": int(goal_latents),
        "latents_unit": LATENT_UNIT,
        "train_mask_rate": round(float(rate), 6),
    }


__all__ = [
    "FRAME_UNIT",
    "LATENT_UNIT",
    "PAPER_CONDITION_FRAMES",
    "PAPER_GOAL_FRAMES",
    "PAPER_REPLAN_EVERY",
    "check_planner_condition",
    "conditioning_record",
    "validate_algorithm1",
]
