"""Algorithm 1's config checks: every goal of a plan is a generated frame; the planner trained on the conditioning."""

from __future__ import annotations

import pytest

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.masks import MaskConfig
from gevrm_cli.models.planner import PlannerConfig
from gevrm_cli.policies.gevrm.algorithm1 import check_planner_condition, validate_algorithm1


def test_validate_algorithm1_bound_is_exact() -> None:
    validate_algorithm1(goal_frames=51, condition_frames=5, replan_every=20, goal_offset=0)  # the paper
    validate_algorithm1(
        goal_frames=25, condition_frames=5, replan_every=20, goal_offset=0
    )  # 20 future: enough
    validate_algorithm1(goal_frames=51, condition_frames=5, replan_every=20, goal_offset=26)
    with pytest.raises(ConfigError) as e:  # the old defaults: 12 future frames for 20 steps
        validate_algorithm1(goal_frames=17, condition_frames=5, replan_every=20, goal_offset=0)
    msg = str(e.value)
    assert "\n" not in msg and "12 future frames < replan_every 20" in msg and ">= 25" in msg
    with pytest.raises(ConfigError, match="goal_offset 27"):
        validate_algorithm1(goal_frames=51, condition_frames=5, replan_every=20, goal_offset=27)
    for bad in ({"condition_frames": 0}, {"replan_every": 0}, {"goal_offset": -1}):
        kw = {"goal_frames": 51, "condition_frames": 5, "replan_every": 20, "goal_offset": 0, **bad}
        with pytest.raises(ConfigError):
            validate_algorithm1(**kw)


def test_check_planner_condition_units_and_refusal() -> None:
    rec = check_planner_condition(PlannerConfig.gevrm(), condition_frames=5, goal_frames=51)
    assert rec["condition_latents"] == 2 and rec["goal_latents"] == 15
    assert rec["frames_unit"] == "pixel frames" and rec["latents_unit"] == "latent frames"
    assert rec["train_mask_rate"] == pytest.approx(0.25, abs=0.005)
    with pytest.raises(
        ConfigError, match=r"5 pixel frames = 2 latent frames of 5: .* 0\.\d+% of its training"
    ):
        check_planner_condition(PlannerConfig.gevrm(), condition_frames=5, goal_frames=17)
    tiny = PlannerConfig.tiny()
    assert check_planner_condition(tiny, 5, 17)["train_mask_rate"] >= 0.25
    with pytest.raises(ConfigError, match="not a legal frame count"):
        check_planner_condition(tiny, 4, 17)
    with pytest.raises(ConfigError, match="smaller than"):
        check_planner_condition(tiny, 17, 17)
    only_one = PlannerConfig.tiny(
        masks=MaskConfig(quarter_head=0.5, condition_prefix=0.25, condition_latents=[1])
    )
    with pytest.raises(ConfigError, match="condition_latents containing 3"):
        check_planner_condition(only_one, 9, 17)


def test_paper_recipe_plans_51_frames_and_validates() -> None:
    from gevrm_cli.config import load_config
    from gevrm_cli.evaluation.config import EvalConfig, policy_block
    from gevrm_cli.policies.gevrm.factory import load_agent_config
    from gevrm_cli.train.planner import PlannerTrainConfig

    e = load_config(EvalConfig, "recipes/calvin_abc_d/eval.yaml", normalize=policy_block, device="cpu")
    c = load_agent_config(e.checkpoint, overrides=e.policy_options)  # what each eval worker runs
    assert (e.policy, c.goals, c.planner) == ("gevrm", "planner", "runs/calvin/planner/checkpoints/last")
    assert (c.goal_frames, c.condition_frames, c.replan_every) == (51, 5, 20)
    validate_algorithm1(c.goal_frames, c.condition_frames, c.replan_every, c.goal_offset)
    p = load_config(PlannerTrainConfig, "recipes/calvin_abc_d/planner.yaml", data="x.h5")
    assert p.clips.frames == c.goal_frames
    assert check_planner_condition(p.planner, c.condition_frames, c.goal_frames)["train_mask_rate"] >= 0.25


def test_the_agent_config_refuses_a_short_plan_through_the_same_check() -> None:
    """GevrmPolicyConfig has no check of its own: its errors are validate_algorithm1's, stride included."""
    from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig

    GevrmPolicyConfig(goal_frames=17, goal_select="final")  # a final-frame goal needs one frame
    GevrmPolicyConfig(goal_frames=17, goal_select="next", plan_stride=4)  # 12 frames x 4 steps >= 20
    with pytest.raises(ConfigError, match="12 future frames < replan_every 20 \\+ goal_offset 0"):
        GevrmPolicyConfig(goal_frames=17, goal_select="next")
    with pytest.raises(ConfigError, match=r"x plan_stride 2 steps < the 29 steps goal_select=offset:10"):
        GevrmPolicyConfig(goal_frames=17, goal_select="offset:10", plan_stride=2)
    with pytest.raises(ConfigError, match=r">= 20, pixel frames"):  # ceil(29 / 2) = 15 frames after 5
        GevrmPolicyConfig(goal_frames=17, goal_select="offset:10", plan_stride=2)
    GevrmPolicyConfig(goal_frames=17, goal_select="next", goals="oracle")  # no plan: nothing to check
