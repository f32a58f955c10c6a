"""A tiny untrained GEVRM closed loop (diffusion policy + a planner stand-in), built identically every
call: a learned policy for the remote and lockstep tests (``--policy evaluation.tinygevrm:make``)."""

from __future__ import annotations

import torch

from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy


def make() -> GevrmPolicy:
    from evaluation.test_gevrm_policy import FakePlanner, tiny_model_config

    torch.manual_seed(0)
    model = DiffusionPolicy(tiny_model_config())
    cfg = GevrmPolicyConfig(replan_every=3, condition_frames=2, goal_frames=6, action_chunk=2)
    return GevrmPolicy(model, cfg, PlannerGoals(FakePlanner(), cfg))
