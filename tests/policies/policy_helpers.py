"""Tiny goal-guided policy configs and batches shared by the policy tests."""

from __future__ import annotations

import torch

from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig


def tiny_config(hidden: int = 128, **kw) -> PolicyModelConfig:
    """16 px, one ResNet stage of width 8, 8 prototypes, chunks of 2, no gripper rule."""
    base = dict(
        encoder=ResNetConfig(depths=(1,), base_width=8),
        alignment=AlignmentConfig(num_prototypes=8, freeze_prototypes_steps=0),
        image_size=16,
        horizon=2,
        score=ScoreNetConfig(hidden_dim=hidden, num_blocks=2, dropout=0.0),
        sa_lambda=0.1,
        gripper_index=None,
    )
    base.update(kw)
    return PolicyModelConfig(**base)


def tiny_data(n: int = 8, s: int = 16, h: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(obs, goal, actions): n random (3, s, s) image pairs and (h, 7) action chunks in [-1, 1]."""
    g = torch.Generator().manual_seed(0)
    return (
        torch.rand(n, 3, s, s, generator=g),
        torch.rand(n, 3, s, s, generator=g),
        torch.rand(n, h, 7, generator=g) * 2 - 1,
    )
