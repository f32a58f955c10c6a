"""Training goals the planner generates (`dataset.goal_plan`): the closed loop's plans, at its replan
points, from its condition frames; which samples get which plan, and how often."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.data.loader import GoalSpec
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError
from gevrm_cli.policies.gevrm import factory
from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig
from gevrm_cli.train.goal_plan import GoalPlanConfig, condition_rows, generate_plan_goals, plan_points
from gevrm_cli.train.policy import PolicyDataConfig, PolicyDataset


class RecordingPlanner:
    """Records each plan's condition frames and instruction; every generated frame is the last
    condition frame + 1 (so a goal can be traced to its plan)."""

    def __init__(self) -> None:
        self.conds: list[torch.Tensor] = []
        self.texts: list[str] = []

    def generate(self, cond_frames, instructions, num_frames, steps=None, cfg_scale=None, generator=None,
                 frames=None):  # fmt: skip
        cond = torch.as_tensor(cond_frames)
        self.conds += [c.clone() for c in cond]
        self.texts += list(instructions)
        n = num_frames if frames is None else len(frames)
        last = (cond[:, -1:].int() + 1).clamp(0, 255).to(torch.uint8)
        return last.expand(-1, n, -1, -1, -1).contiguous()


def _dataset(path: Path, lang_only: bool = True) -> PolicyDataset:
    cfg = PolicyDataConfig(goal=GoalSpec(mode="last"), lang_only=lang_only)  # type: ignore[arg-type]
    return PolicyDataset(path, cfg, horizon=2, image_size=32)


def test_condition_rows_are_the_agents_history_padded_with_the_subtasks_first_frame() -> None:
    cfg = GoalPlanConfig(planner="p", replan_every=20, condition_frames=5, goal_frames=17)
    assert condition_rows(100, 0, cfg, 4).tolist() == [100] * 5
    assert condition_rows(100, 1, cfg, 4).tolist() == [104, 108, 112, 116, 120]
    assert condition_rows(30, 1, GoalPlanConfig(replan_every=10), 4).tolist() == [30, 30, 32, 36, 40]


def test_planned_goals_are_the_closed_loops_plans_at_its_replan_points(
    tiny_h5: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from evaluation.test_gevrm_policy import ScriptedModel, tiny_model_config

    stride, every = 2, 10
    train_side = RecordingPlanner()
    monkeypatch.setattr(factory, "load_planner", lambda path: train_side)
    monkeypatch.setattr(factory, "planner_clips", lambda path: (32, stride))
    data = _dataset(tiny_h5)
    cfg = GoalPlanConfig(planner="p", replan_every=every, condition_frames=5, goal_frames=9, batch_size=4)
    points, goals = generate_plan_goals(str(tiny_h5), "rgb_static", data.windows, 32, cfg)
    # 3 windows of 30 frames, samples on 29 of them (horizon 2): plans at steps 0, 10, 20
    assert points.tolist() == [[w, k] for w in range(3) for k in range(3)]
    assert goals.shape == (9, 3, 32, 32) and goals.dtype == np.uint8

    # The closed loop on window 1's frames plans from the same condition frames and instruction.
    loop_side = RecordingPlanner()
    agent_cfg = GevrmPolicyConfig(replan_every=every, condition_frames=5, goal_frames=9, goal_select="final",
                                  action_chunk=1, plan_stride=stride, planner_size=32)  # fmt: skip
    policy = GevrmPolicy(ScriptedModel(tiny_model_config()), agent_cfg, PlannerGoals(loop_side, agent_cfg))
    policy.reset()
    with GevrmFile(tiny_h5) as f:
        ds = f.open_camera("rgb_static")
        frames = f.read_chw(ds, 30, 60, 1, (32, 32)).transpose(0, 2, 3, 1)
    for img in frames[:29]:
        policy.step({"rgb_obs": {"rgb_static": np.ascontiguousarray(img)}}, str(data.windows.lang_ann[1]))
    assert len(loop_side.conds) == 3
    for k in range(3):
        assert torch.equal(loop_side.conds[k], train_side.conds[3 + k]), f"plan {k}"
        assert loop_side.texts[k] == train_side.texts[3 + k] == "turn on the light"
        want = (loop_side.conds[k][-1].int() + 1).permute(2, 0, 1).numpy()
        np.testing.assert_array_equal(goals[3 + k], want)  # the plan's last frame, at the policy's size


def test_samples_get_the_plan_of_their_windows_latest_replan_point_at_the_stated_rate(tiny_h5: Path) -> None:
    data = _dataset(tiny_h5)
    points = plan_points(data.windows, 10)
    frames = np.stack([np.full((3, 32, 32), i, np.uint8) for i in range(len(points))])
    data.use_planned_goals(points, frames, prob=1.0, replan_every=10)
    w = data.windows
    for i in range(len(data)):
        li = int(w.row_lang[i])
        k = (int(w.rows[i]) - int(w.lang_start[li])) // 10
        assert int(data[i]["goal"][0, 0, 0]) == points.tolist().index([li, k])
    data.use_planned_goals(points, frames, prob=0.0, replan_every=10)
    real = data[0]["goal"].numpy()
    assert not np.array_equal(real, frames[0])
    data.use_planned_goals(points, frames, prob=0.5, replan_every=10)
    torch.manual_seed(0)
    hits = sum(not np.array_equal(data[i]["goal"].numpy(), data.windows[i]["goal.rgb_static"].numpy())
               for i in range(len(data)))  # fmt: skip
    assert 0.3 < hits / len(data) < 0.7


def test_a_real_planner_gives_seeded_goals_and_bad_settings_are_refused(
    tiny_h5: Path, tiny_planner, tmp_path: Path
) -> None:
    run, _ = tiny_planner
    data = _dataset(tiny_h5)
    cfg = GoalPlanConfig(planner=str(run), replan_every=15, condition_frames=1, goal_frames=9, steps=2)
    points, a = generate_plan_goals(str(tiny_h5), "rgb_static", data.windows, 16, cfg)
    _, b = generate_plan_goals(str(tiny_h5), "rgb_static", data.windows, 16, cfg)
    assert len(points) == 6 and a.shape == (6, 3, 16, 16)
    np.testing.assert_array_equal(a, b)  # the seeds are fixed: a resumed run sees the same goals
    assert len({g.tobytes() for g in a}) == 6
    with pytest.raises(ConfigError, match="lang_only"):
        plan_points(_dataset(tiny_h5, lang_only=False).windows, 10)
    with pytest.raises(ConfigError, match="prob"):
        GoalPlanConfig(prob=2.0)
    with pytest.raises(ConfigError, match="condition_frames"):
        GoalPlanConfig(condition_frames=9, goal_frames=9)

    from gevrm_cli.config import load_config
    from gevrm_cli.train.policy import PolicyTrainConfig, train_policy

    both = load_config(
        PolicyTrainConfig, "recipes/minicalvin/policy.yaml",
        [f"dataset.goal_recon.vae={run}", f"dataset.goal_plan.planner={run}", f"train.out={tmp_path / 'p'}"],
        data=str(tiny_h5),
    )  # fmt: skip
    with pytest.raises(ConfigError, match="not both"):
        train_policy(both)
    assert not (tmp_path / "p").exists()
