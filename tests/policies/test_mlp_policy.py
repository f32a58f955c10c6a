"""Deterministic MLP baseline: overfits, handles normalised actions, binarises the gripper, save → load."""

from __future__ import annotations

import pytest
import torch

from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.policies.gevrm.modeling import MLPPolicy


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: intra-op threads only oversubscribe them for these tiny models.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(**kw) -> PolicyModelConfig:
    base = dict(
        kind="mlp",
        encoder=ResNetConfig(depths=(1,), base_width=8),
        alignment=AlignmentConfig(num_prototypes=8, freeze_prototypes_steps=0),
        image_size=16,
        horizon=2,
        score=ScoreNetConfig(hidden_dim=64, num_blocks=2, dropout=0.0),
        sa_lambda=0.1,
        gripper_index=None,
    )
    base.update(kw)
    return PolicyModelConfig(**base)


def tiny_data(n: int = 8, s: int = 16, h: int = 2):
    g = torch.Generator().manual_seed(0)
    return (
        torch.rand(n, 3, s, s, generator=g),
        torch.rand(n, 3, s, s, generator=g),
        torch.rand(n, h, 7, generator=g) * 2 - 1,
    )


def test_mlp_overfits_normalised_actions_and_roundtrips():
    torch.manual_seed(0)
    o, g, a = tiny_data()
    raw = a * torch.tensor([5.0, 1, 1, 1, 1, 1, 0.1]) + 3.0  # Bridge-like: far from unit scale
    mean = raw.reshape(-1, 7).mean(0).tolist()
    std = raw.reshape(-1, 7).std(0).tolist()
    m = MLPPolicy(tiny_config(action_norm="normal", action_mean=mean, action_std=std))
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    for _ in range(150):
        loss, _ = m(o, g, raw)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    pred = m.sample(o, g)
    rel = ((pred - raw).abs() / torch.tensor(std)).mean()
    assert rel < 0.05, rel  # measured ≈ 0.003 of a standard deviation
    m2 = build_policy_model(from_dict(PolicyModelConfig, to_dict(m.config)))
    assert isinstance(m2, MLPPolicy)
    m2.load_state_dict(m.state_dict())
    torch.testing.assert_close(m2.eval().sample(o, g), pred)


def test_gripper_binarised_at_execution():
    m = MLPPolicy(tiny_config(gripper_index=6))
    a = torch.tensor([[[0.3, 0, 0, 0, 0, 0, -0.01], [0, 0, 0, 0, 0, 0, 0.2]]])
    out = m.postprocess(a)
    assert out[0, :, 6].tolist() == [-1.0, 1.0] and out[0, 0, 0].item() == pytest.approx(0.3)


def test_normal_action_norm_requires_stats():
    with pytest.raises(ValueError, match="action_mean"):
        MLPPolicy(tiny_config(action_norm="normal"))
    with pytest.raises(ValueError, match="together"):
        PolicyModelConfig(action_mean=[0.0] * 7)
