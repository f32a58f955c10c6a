"""Deterministic MLP goal-guided policy: the "MLP" baseline of the GEVRM paper's Table 7.

Same encoders f_ψ / f_ψ' and state alignment as the diffusion policy; the head is the same
MLP-ResNet trunk on [z, ẑ] regressing the (normalised) action chunk with a squared error summed
over action dimensions (the same scale as J_φ). One forward per query, no denoising loop.
The "no SA" ablation is not this class: it is the diffusion policy with ``sa_lambda = 0``.
"""

from __future__ import annotations

import torch

from gevrm_cli.models.policy_base import GoalConditionedPolicy, MLPResNet, PolicyModelConfig


class MLPPolicy(GoalConditionedPolicy):
    """a = MLP([z, ẑ]), trained by regression (+ λ J_ψ)."""

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        self.head = MLPResNet(2 * self.feature_dim, config.horizon * config.action_dim, config.score)

    def _predict(self, z: torch.Tensor, z_hat: torch.Tensor) -> torch.Tensor:
        b = z.shape[0]
        return self.head(torch.cat([z, z_hat], dim=1)).view(b, self.config.horizon, self.config.action_dim)

    def forward(
        self, obs: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        self._check(obs, goal, actions)
        z, z_hat = self.encode(obs, goal)
        sa, info = self.alignment_loss(z, z_hat)
        bc = ((self._predict(z, z_hat) - self.normalizer.normalize(actions)) ** 2).sum(-1).mean()
        return bc + self.config.sa_lambda * sa, {"bc_loss": bc.detach(), **info}

    @torch.no_grad()
    def sample_from_features(
        self, z: torch.Tensor, z_hat: torch.Tensor, *args: object, **kwargs: object
    ) -> torch.Tensor:
        """Deterministic: ``steps``/``temperature``/``generator`` of ``sample`` are ignored."""
        clip = self.config.score.clip_sample
        return self.normalizer.unnormalize(self._predict(z, z_hat).clamp(-clip, clip))


__all__ = ["MLPPolicy"]
