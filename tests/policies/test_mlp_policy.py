"""Deterministic MLP baseline: overfits, handles normalised actions, binarises the gripper, save → load."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import tiny_config as base_config
from policy_helpers import tiny_data

from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.policies.gevrm.networks import MLPPolicy


def tiny_config(**kw) -> PolicyModelConfig:
    return base_config(hidden=64, kind="mlp", **kw)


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
