"""The policy factory: every kind builds, saves, loads to the same outputs and acts in the closed loop;
the agent's settings come from the YAML and the planner checkpoint; the package knows no simulator."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.checkpoint import save_checkpoint
from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import (
    POLICY_CLASSES,
    build_policy_model,
    load_agent,
    load_agent_config,
    load_policy_model,
)

PKG = Path(__file__).resolve().parents[2] / "gevrm_cli" / "policies"


def tiny(kind: str) -> PolicyModelConfig:
    return PolicyModelConfig(
        kind=kind,  # type: ignore[arg-type]
        encoder=ResNetConfig(depths=(1,), base_width=8),
        alignment=AlignmentConfig(num_prototypes=8),
        image_size=16,
        score=ScoreNetConfig(hidden_dim=16, num_blocks=1, diffusion_steps=4),
        lowdim=["robot_obs"] if kind.startswith("state") else [],
    )


class StillGoals:
    """A goal source whose plan is the current frame repeated (no simulator, no planner)."""

    kind = "oracle"
    stride = 1

    def __init__(self, config: GevrmPolicyConfig) -> None:
        self.config, self.plans = config, 0

    def reset(self) -> None:
        pass

    def bind(self, env, task) -> None:
        pass

    def fork(self) -> StillGoals:
        return StillGoals(self.config)

    def plan(self, history, instruction, generator) -> torch.Tensor:
        self.plans += 1
        return torch.from_numpy(np.stack([history[-1]] * 3))


def _save(model, root: Path) -> Path:
    return save_checkpoint(
        root / "checkpoints", 1, model.state_dict(), {"kind": "policy", "model": to_dict(model.config)}
    )


@pytest.mark.parametrize("kind", sorted(POLICY_CLASSES))
def test_every_kind_saves_loads_to_the_same_actions_and_acts(kind: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = build_policy_model(tiny(kind)).eval()
    assert type(model) is POLICY_CLASSES[kind]
    folder = _save(model, tmp_path)
    loaded = load_policy_model(folder)
    x = torch.rand(2, 3, 16, 16)
    low = torch.rand(2, 18) if kind.startswith("state") else None
    imgs = (None, None) if kind.startswith("state") else (x, x)
    want = model.sample(*imgs, generator=torch.Generator().manual_seed(1), lowdim=low)
    got = loaded.sample(*imgs, generator=torch.Generator().manual_seed(1), lowdim=low)
    torch.testing.assert_close(got, want)
    assert got.shape == (2, 4, 7)

    agent = load_agent(str(folder), oracle=StillGoals)  # a checkpoint folder runs with oracle goals
    assert agent.config.goals == "oracle" and agent.describe()["kind"] == kind
    obs = {"rgb_obs": {"rgb_static": np.zeros((16, 16, 3), np.uint8)}, "robot_obs": np.zeros(15)}
    agent.reset()
    a = agent.step(obs, "open the drawer")
    assert a.shape == (7,) and a[6] in (-1.0, 1.0)
    assert (agent.goals is None) == (kind.startswith("state"))  # the state baselines need no goal images


def test_oracle_goals_are_supplied_by_the_caller(tmp_path: Path) -> None:
    folder = _save(build_policy_model(tiny("mlp")), tmp_path)
    with pytest.raises(ConfigError, match="simulator"):
        load_agent(str(folder))
    yaml = tmp_path / "gevrm.yaml"
    yaml.write_text("checkpoint: checkpoints/last\ngoals: planner\n")
    with pytest.raises(ConfigError, match="planner"):
        load_agent(str(yaml))
    with pytest.raises(ConfigError, match="checkpoint"):
        load_agent_config(None)


def test_the_planners_training_size_and_interval_become_typed_config(tmp_path: Path) -> None:
    folder = _save(build_policy_model(tiny("mlp")), tmp_path)
    torch.manual_seed(0)
    clips = {"size": 32, "frame_interval": 2}
    planner_dir = save_checkpoint(
        tmp_path / "planner", 1, Planner(PlannerConfig.tiny()).state_dict(),
        {"kind": "planner", "planner": to_dict(PlannerConfig.tiny()), "clips": clips},
    )  # fmt: skip
    yaml = tmp_path / "gevrm.yaml"
    yaml.write_text(
        f"checkpoint: {folder.relative_to(tmp_path)}\nplanner: {planner_dir}\n"  # relative to the YAML
        "replan_every: 4\ngoal_frames: 17\ncondition_frames: 5\nplanner_steps: 1\n"
    )
    agent = load_agent(str(yaml))
    assert (agent.config.planner_size, agent.config.plan_stride) == (32, 2)
    assert agent.goals.stride == 2 and agent._history.maxlen == 9  # 5 condition frames, 2 steps apart
    yaml.write_text(yaml.read_text() + "planner_size: 16\nplan_stride: 1\n")  # the YAML's own values win
    agent = load_agent(str(yaml))
    assert (agent.config.planner_size, agent.config.plan_stride) == (16, 1)
    a = agent.step({"rgb_obs": {"rgb_static": np.zeros((24, 24, 3), np.uint8)}}, "open the drawer")
    assert a.shape == (7,) and agent.n_plans == 1


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):  # deferred imports inside functions count too
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_the_policy_package_knows_no_simulator_evaluation_or_training() -> None:
    banned = ("gevrm_cli.sim", "gevrm_cli.evaluation", "gevrm_cli.train", "gevrm_cli.cli")
    offenders = [
        f"{p.relative_to(PKG)}: {m}" for p in PKG.rglob("*.py") for m in _imports(p) if m.startswith(banned)
    ]
    assert not offenders, offenders


@pytest.mark.parametrize("fusion", ["early", "late"])
def test_goal_fusion_and_feature_scale_options_learn_a_goal_dependent_action(fusion: str) -> None:
    """A tiny policy must read the goal image to fit actions that depend only on the goal."""
    from gevrm_cli.models.resnet import ResNetConfig
    from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig

    torch.manual_seed(0)
    cfg = PolicyModelConfig(
        kind="mlp", goal_fusion=fusion, sa_lambda=0.0, feature_scale=8.0, image_size=16, horizon=1,
        encoder=ResNetConfig(depths=(1,), base_width=8, groups=4, pooling="spatial_softmax"),
        score=ScoreNetConfig(num_blocks=1, hidden_dim=32),
    )  # fmt: skip
    model = build_policy_model(cfg)
    assert model.cond_dim == (1 if fusion == "early" else 2) * cfg.encoder.out_dim
    obs = torch.rand(8, 3, 16, 16)
    goal = torch.zeros(8, 3, 16, 16)
    goal[:4, :, :8] = 1.0  # goal: bright top half → action +0.5, bright bottom half → -0.5
    goal[4:, :, 8:] = 1.0
    actions = torch.zeros(8, 1, 7)
    actions[:4, :, :6], actions[4:, :, :6] = 0.5, -0.5
    actions[..., 6] = 1.0
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss, _ = model(obs, goal, actions)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first / 10
    with pytest.raises(ValueError, match="sa_lambda"):
        PolicyModelConfig(goal_fusion="early", sa_lambda=1.0)
