"""GEVRM closed loop (Algorithm 1): re-planning, goal indexing, open-loop chunks, chains on real/fake envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evaluation.evalfakes import FakeEnv
from gevrm_cli.config import to_dict
from gevrm_cli.evaluation.oracle_goals import OracleGoals
from gevrm_cli.evaluation.rollout import run_chain
from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy

CONDITION = {
    "led": 0,
    "lightbulb": 0,
    "slider": "right",
    "drawer": "closed",
    "red_block": "table",
    "blue_block": "table",
    "pink_block": "slider_left",
    "grasped": 0,
}
TASKS = ("push_blue_block_right", "open_drawer", "turn_on_led", "lift_blue_block_table", "place_in_drawer")


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_model_config(**kw) -> PolicyModelConfig:
    base = dict(
        encoder=ResNetConfig(depths=(1,), base_width=8),
        alignment=AlignmentConfig(num_prototypes=8),
        image_size=16,
        horizon=4,
        score=ScoreNetConfig(hidden_dim=16, num_blocks=1),
    )
    base.update(kw)
    return PolicyModelConfig(**base)


class ScriptedModel(DiffusionPolicy):
    """Query q returns the chunk x = [10q, 10q+1, ...], gripper alternating; records the goal it saw."""

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        self.goal_means: list[float] = []

    def sample(self, obs, goal, steps=None, temperature=1.0, generator=None, lowdim=None):
        q = len(self.goal_means)
        self.goal_means.append(float(goal.mean()))
        out = torch.zeros(1, self.config.horizon, 7)
        out[0, :, 0] = 10 * q + torch.arange(self.config.horizon, dtype=torch.float32)
        out[0, :, 6] = 0.3 if q % 2 == 0 else -0.3
        return out


class FakePlanner:
    """Frame j of every generated clip is filled with 4·j, so the goal index can be read off the pixels."""

    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, list[str], int]] = []

    def generate(
        self, cond_frames, instructions, num_frames, steps=None, cfg_scale=None, generator=None, frames=None
    ):
        cond = np.asarray(cond_frames)
        self.calls.append((cond.copy(), list(instructions), num_frames))
        self.frames = frames
        b, _, h, w, _ = cond.shape
        clip = np.zeros((b, num_frames, h, w, 3), np.uint8)
        for j in range(num_frames):
            clip[:, j] = 4 * j
        return torch.from_numpy(clip if frames is None else clip[:, list(frames)])


def planned(model, cfg: GevrmPolicyConfig, planner) -> GevrmPolicy:
    """The closed loop with planner goals (what factory.load_agent builds for goals=planner)."""
    return GevrmPolicy(model, cfg, PlannerGoals(planner, cfg))


def _obs(value: int, size: int = 16) -> dict:
    return {"rgb_obs": {"rgb_static": np.full((size, size, 3), value, np.uint8)}}


def _goal_index(mean: float, condition_frames: int) -> int:
    return round(mean * 255 / 4) - condition_frames


def test_chunks_are_executed_open_loop_in_order_and_goals_follow_algorithm_1():
    model, planner = ScriptedModel(tiny_model_config()), FakePlanner()
    cfg = GevrmPolicyConfig(replan_every=6, action_chunk=3, condition_frames=5, goal_frames=17)
    pol = planned(model, cfg, planner)
    actions = [pol.step(_obs(t), "open the drawer") for t in range(9)]
    assert [a[0] for a in actions] == [0, 1, 2, 10, 11, 12, 20, 21, 22]  # first 3 of each chunk, in order
    assert [a[6] for a in actions] == [1, 1, 1, -1, -1, -1, 1, 1, 1]  # gripper binarised to ±1
    assert pol.n_queries == 3 and pol.n_plans == 2  # re-plan once L_test = 6 steps have passed
    # Local step l tracks generated frame l: queries at l = 0, 3, then 0 of the new plan.
    assert [_goal_index(m, 5) for m in model.goal_means] == [0, 3, 0]
    first, second = planner.calls[0][0], planner.calls[1][0]
    assert first.shape == (1, 5, 16, 16, 3) and (first == 0).all()  # history padded with the first frame
    assert [int(second[0, i, 0, 0, 0]) for i in range(5)] == [2, 3, 4, 5, 6]  # the last 5 observations
    assert planner.calls[0][1] == ["open the drawer"] and planner.calls[0][2] == 17


def test_reset_drops_queued_actions_and_goals():
    model, planner = ScriptedModel(tiny_model_config()), FakePlanner()
    pol = planned(model, GevrmPolicyConfig(action_chunk=4), planner)
    pol.step(_obs(0), "a")
    pol.reset()
    assert pol.step(_obs(0), "b")[0] == 10  # a fresh query, not the queued action 1
    assert len(planner.calls) == 2 and planner.calls[1][1] == ["b"]


def test_a_plan_too_short_for_the_replan_interval_is_refused():
    # Algorithm 1's old defaults: 17 frames, 5 condition frames -> 12 goals for a 20-step interval
    from gevrm_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="12 future frames < replan_every 20 \\+ goal_offset 0"):
        GevrmPolicyConfig(goal_frames=17, condition_frames=5, replan_every=20)
    with pytest.raises(ConfigError, match="replan_every 100 \\+ goal_offset 10.*>= 111"):
        GevrmPolicyConfig(replan_every=100, goal_offset=10, condition_frames=1, goal_frames=9)
    GevrmPolicyConfig(
        goal_frames=17, condition_frames=5, replan_every=20, goals="oracle"
    )  # oracle: no plan length
    GevrmPolicyConfig(goal_frames=17, condition_frames=5, replan_every=20, goal_select="final")


@pytest.mark.parametrize(
    ("select", "expected"),
    [("next", [0, 1, 2, 3, 0, 1]), ("offset:3", [2, 3, 4, 5, 2, 3]), ("hold", [3, 3, 3, 3, 3, 3]),
     ("final", [11, 11, 11, 11, 11, 11])],
)  # fmt: skip
def test_goal_select_picks_the_documented_frame_of_each_plan(select, expected):
    model, planner = ScriptedModel(tiny_model_config(horizon=1)), FakePlanner()
    cfg = GevrmPolicyConfig(replan_every=4, goal_select=select, condition_frames=5, goal_frames=17)
    pol = planned(model, cfg, planner)
    for t in range(6):
        pol.step(_obs(t), "a")
    assert [_goal_index(m, 5) for m in model.goal_means] == expected
    assert pol.n_plans == 2 and pol.n_clamped == 0
    assert pol.describe()["goal_select"] == select
    assert planner.frames == ([16] if select == "final" else None)  # final decodes only the frame it reads


@pytest.mark.parametrize("select", ["final", "next"])
def test_goal_residual_adds_the_plans_change_to_the_real_current_frame(select):
    # FakePlanner decodes frame j as 4·j: the current frame (index 4) as 16, the plan's last as 64
    model, planner = ScriptedModel(tiny_model_config(horizon=1)), FakePlanner()
    cfg = GevrmPolicyConfig(
        replan_every=4, goal_select=select, condition_frames=5, goal_frames=17, goal_residual=True
    )
    pol = planned(model, cfg, planner)
    pol.step(_obs(10), "a")
    assert planner.frames == ([4, 16] if select == "final" else None)
    step = 16 if select == "final" else 5  # the goal frame's index in the clip
    assert round(model.goal_means[0] * 255) == 10 + 4 * step - 16
    with pytest.raises(ValueError, match="goal_residual"):
        GevrmPolicyConfig(goals="oracle", goal_residual=True)


def test_goal_select_is_validated():
    with pytest.raises(ValueError, match="goal_select"):
        GevrmPolicyConfig(goal_select="offset:0")
    with pytest.raises(ValueError, match="goal_select"):
        GevrmPolicyConfig(goal_select="later")


def test_temporal_ensembling_averages_overlapping_chunk_predictions():
    model, planner = ScriptedModel(tiny_model_config(horizon=3)), FakePlanner()
    cfg = GevrmPolicyConfig(replan_every=4, ensemble=0.0, condition_frames=5, goal_frames=17)
    pol = planned(model, cfg, planner)
    got = [pol.step(_obs(t), "a")[0] for t in range(4)]
    # query q predicts 10q + i for step q + i; with m = 0 the weights are equal:
    # t0: 0; t1: mean(1, 10); t2: mean(2, 11, 20); t3: mean(12, 21, 30) (chunk 0 no longer covers t3)
    assert got == pytest.approx([0.0, 5.5, 11.0, 21.0])
    assert pol.n_queries == 4  # ensembling queries every step
    with pytest.raises(ValueError, match="ensemble"):
        GevrmPolicyConfig(ensemble=0.01, action_chunk=2)


def test_invalid_settings_are_refused():
    model = ScriptedModel(tiny_model_config(horizon=2))
    with pytest.raises(ValueError, match="action_chunk"):
        planned(model, GevrmPolicyConfig(action_chunk=3), FakePlanner())
    with pytest.raises(ValueError, match="planner"):
        GevrmPolicy(model, GevrmPolicyConfig())
    with pytest.raises(ValueError, match="goal_frames"):
        GevrmPolicyConfig(condition_frames=5, goal_frames=5)
    with pytest.raises(ValueError, match="rgb_static"):
        planned(model, GevrmPolicyConfig(), FakePlanner()).step({"rgb_obs": {}}, "a")


def test_a_chain_on_the_fake_env_runs_all_five_subtasks():
    model, planner = ScriptedModel(tiny_model_config()), FakePlanner()
    pol = planned(model, GevrmPolicyConfig(replan_every=4, action_chunk=2), planner)
    res = run_chain(FakeEnv(), pol, chain=0, condition=CONDITION, tasks=TASKS, ep_len=20)
    assert res.error is None and res.completed == 5
    assert len({c[1][0] for c in planner.calls}) == 5  # one instruction per subtask reached the planner


def _save_tiny_checkpoint(tmp_path):
    from gevrm_cli.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = DiffusionPolicy(tiny_model_config(image_size=32))
    cfg = {"kind": "policy", "model": to_dict(model.config)}
    return save_checkpoint(tmp_path / "checkpoints", 1, model.state_dict(), cfg), model


def test_closed_loop_on_the_embedded_benchmark_with_tiny_planner_and_oracle(tmp_path):
    from gevrm_cli.evaluation.envs.builtin import BuiltinEvalEnv
    from gevrm_cli.evaluation.policy_loader import load_policy
    from gevrm_cli.models.planner import Planner, PlannerConfig
    from gevrm_cli.policies.gevrm.factory import load_policy_model

    folder, model = _save_tiny_checkpoint(tmp_path)
    loaded = load_policy_model(folder)
    x = torch.rand(1, 3, 32, 32)
    g = torch.Generator().manual_seed(0)
    a = model.eval().sample(x, x, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(loaded.sample(x, x, generator=g), a)  # save → load → same actions

    from gevrm_cli.checkpoint import save_checkpoint

    torch.manual_seed(0)
    planner_cfg = {"kind": "planner", "planner": to_dict(PlannerConfig.tiny()), "clips": {"size": 32}}
    planner_dir = save_checkpoint(
        tmp_path / "planner", 1, Planner(PlannerConfig.tiny()).state_dict(), planner_cfg
    )
    plan_yaml = tmp_path / "gevrm_planner.yaml"
    plan_yaml.write_text(
        f"checkpoint: {folder}\nplanner: {planner_dir}\nreplan_every: 4\naction_chunk: 2\n"
        "goal_frames: 17\nplanner_steps: 2\nsampling_steps: 5\n"
    )
    pol = load_policy("gevrm", checkpoint=str(plan_yaml))
    env = BuiltinEvalEnv(static_size=32, gripper_size=0)
    res = run_chain(env, pol, chain=0, condition=CONDITION, tasks=TASKS, ep_len=6)
    assert res.error is None and res.steps[0] == 6, res  # the untrained policy fails subtask 1 in 6 steps
    assert pol.n_plans == 2 and pol.n_queries == 3

    yaml_path = tmp_path / "gevrm.yaml"
    yaml_path.write_text(
        f"checkpoint: {folder}\ngoals: oracle\noracle_max_steps: 6\nreplan_every: 3\naction_chunk: 1\n"
    )
    oracle = load_policy("gevrm", checkpoint=str(yaml_path))
    assert isinstance(oracle, GevrmPolicy) and oracle.describe()["privileged"]
    env.reset_to(CONDITION)
    before = env.raw.get_obs()
    oracle.reset()
    oracle.bind(env.raw, TASKS[0])
    after = env.raw.get_obs()
    np.testing.assert_allclose(after["robot_obs"], before["robot_obs"], atol=1e-4)  # env restored
    assert len(oracle.goals.frames) == 7
    res = run_chain(env, oracle, chain=0, condition=CONDITION, tasks=TASKS, ep_len=4)
    assert res.error is None, res.error


def test_oracle_goals_follow_the_policys_progress_along_the_recorded_rollout():
    model = ScriptedModel(tiny_model_config(horizon=1))
    cfg = GevrmPolicyConfig(goals="oracle", replan_every=1, goal_select="offset:2")
    pol = GevrmPolicy(model, cfg, OracleGoals(cfg))
    frames = [np.full((16, 16, 3), 12 * i, np.uint8) for i in range(20)]  # a distinct frame per step
    pol.goals.record(frames)
    for seen in (7, 7, 3, 15):  # the policy's image: where it is along the demonstration
        pol.step(_obs(12 * seen), "a")
    # goal = 2 frames past the nearest recorded frame; progress never moves backwards (3 -> stays at 7)
    assert [round(m * 255 / 12) for m in model.goal_means] == [9, 9, 9, 17]
    cfg = GevrmPolicyConfig(goals="oracle", goal_select="final")
    final = GevrmPolicy(ScriptedModel(tiny_model_config(horizon=1)), cfg, OracleGoals(cfg))
    final.goals.record(frames)
    final.step(_obs(0), "a")
    assert round(final.model.goal_means[0] * 255 / 12) == 19  # the subtask's final frame
    final.reset()
    with pytest.raises(RuntimeError, match="bind"):  # reset forgets the rollout of the last subtask
        final.step(_obs(0), "a")


def test_the_goal_source_must_match_the_goals_setting_and_task_inputs_need_task_vector():
    model = ScriptedModel(tiny_model_config())
    oracle_cfg = GevrmPolicyConfig(goals="oracle")
    with pytest.raises(ValueError, match="gives oracle goals"):
        GevrmPolicy(model, GevrmPolicyConfig(), OracleGoals(oracle_cfg))
    with pytest.raises(ValueError, match="task_vector"):
        GevrmPolicy(ScriptedModel(tiny_model_config(lowdim=["task"])), oracle_cfg, OracleGoals(oracle_cfg))


def test_forks_share_the_planner_but_not_the_oracle_rollout():
    model = ScriptedModel(tiny_model_config())
    pol = planned(model, GevrmPolicyConfig(), FakePlanner())
    assert pol.fork().goals is pol.goals and pol.fork().planner is pol.planner
    cfg = GevrmPolicyConfig(goals="oracle")
    oracle = GevrmPolicy(model, cfg, OracleGoals(cfg))
    oracle.goals.record([np.zeros((16, 16, 3), np.uint8)] * 3)
    twin = oracle.fork()
    assert twin.goals is not oracle.goals and twin.goals.frames is None and twin.planner is None


def test_policy_settings_from_set_override_the_agent_yaml(tmp_path):
    """`--set policy.replan_every=10` reaches the closed loop over the YAML's own value (it was dropped)."""
    from gevrm_cli.config import load_config
    from gevrm_cli.evaluation.config import EvalConfig, policy_block
    from gevrm_cli.evaluation.policy_loader import load_policy

    folder, _ = _save_tiny_checkpoint(tmp_path)
    yaml_path = tmp_path / "gevrm.yaml"
    yaml_path.write_text(f"checkpoint: {folder}\ngoals: oracle\nreplan_every: 3\n")
    cfg = load_config(
        EvalConfig,
        None,
        ["policy.replan_every=10", "policy.temperature=0"],
        normalize=policy_block,
        policy="gevrm",
        checkpoint=str(yaml_path),
        action_chunk=2,
    )
    assert cfg.policy_options == {"replan_every": 10, "temperature": 0, "action_chunk": 2}
    pol = load_policy(cfg.policy, cfg.checkpoint, options=cfg.policy_options)
    assert (pol.config.replan_every, pol.config.temperature, pol.config.action_chunk) == (10, 0.0, 2)
    assert pol.config.goals == "oracle"  # what the YAML set and no --set touched stays
    plain = load_policy("gevrm", str(folder), options={"replan_every": 7})  # a checkpoint folder too
    assert plain.config.replan_every == 7 and plain.config.goals == "oracle"


class _RecordedOracle(OracleGoals):
    """OracleGoals whose bind records fixed frames (the expert's rollout needs the real simulator)."""

    def bind(self, env, task):
        frames = []
        for i in range(6):
            f = np.full((16, 16, 3), 30 * i, np.uint8)
            f[:8, :, 1] = 220  # structure, so that a rotation changes pixels
            frames.append(f)
        self.clean = [f.copy() for f in frames]
        self.record(frames)


class _GoalRecorder(ScriptedModel):
    def sample(self, obs, goal, **kw):
        self.obs_seen = [*getattr(self, "obs_seen", []), obs.clone()]
        return super().sample(obs, goal, **kw)


@pytest.mark.parametrize("kind", ["rotation", "noise"])
def test_oracle_perturbed_shows_the_goal_through_the_subtasks_own_perturbation(kind):
    from gevrm_cli.perturb import Perturber, apply_params

    runs = {}
    for on in (False, True):
        cfg = GevrmPolicyConfig(goals="oracle", goal_select="final", replan_every=20, oracle_perturbed=on)
        model = _GoalRecorder(tiny_model_config(horizon=1))
        pol = GevrmPolicy(model, cfg, _RecordedOracle(cfg))
        perturber = Perturber(kind, seed=5)
        res = run_chain(FakeEnv(), pol, chain=0, condition=CONDITION, tasks=TASKS[:1], ep_len=3,
                        perturber=perturber, perturb_seed=5, arm=kind)  # fmt: skip
        assert res.error is None, res.error
        runs[on] = (pol, model, perturber)
    (off, off_model, _), (on, on_model, perturber) = runs[False], runs[True]
    np.testing.assert_array_equal(off.goals.frames[-1], off.goals.clean[-1])  # off: the clean camera's
    assert not np.array_equal(on.goals.frames[-1], on.goals.clean[-1])
    if kind == "rotation":  # one draw per subtask: the goal went through the observations' own draw
        expected = apply_params(on.goals.clean[-1].copy(), kind, perturber.params[(16, 16)])
        np.testing.assert_array_equal(on.goals.frames[-1], expected)
    # the goals' perturbation used a copy: the observations saw the same perturbed pixels either way
    assert len(on_model.obs_seen) == len(off_model.obs_seen) >= 2
    for a, b in zip(on_model.obs_seen, off_model.obs_seen):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="oracle_perturbed under goals: planner"):
        GevrmPolicyConfig(oracle_perturbed=True)
