"""Deterministic MLP goal-guided policy: the "MLP" baseline of the GEVRM paper's Table 7.

Same encoders f_ψ / f_ψ' and state alignment as the diffusion policy; the head is the same
MLP-ResNet trunk on [z, ẑ] regressing the (normalised) action chunk with a squared error summed
over action dimensions (the same scale as J_φ). One forward per query, no denoising loop.
The "no SA" ablation is not this class: it is the diffusion policy with ``sa_lambda = 0``.
With ``kind="state"`` the same class is the privileged-state baseline: no encoders, the head sees
only the normalised lowdim vector (e.g. robot_obs + scene_obs + task one-hot).
"""

from __future__ import annotations

import torch

from gevrm_cli.models.policy_base import GoalConditionedPolicy, MLPResNet, PolicyModelConfig


class MLPPolicy(GoalConditionedPolicy):
    """a = MLP([z, ẑ, lowdim]), trained by regression (+ λ J_ψ)."""

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        self.head = MLPResNet(self.cond_dim, config.horizon * config.action_dim, config.score)

    def _predict(self, cond: torch.Tensor) -> torch.Tensor:
        return self.head(cond).view(cond.shape[0], self.config.horizon, self.config.action_dim)

    def forward(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        actions: torch.Tensor,
        lowdim: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        self._check(obs, goal, actions, lowdim=lowdim)
        cond, z, z_hat = self.condition(obs, goal, lowdim)
        sa, info = self.alignment_loss(z, z_hat)
        bc = ((self._predict(cond) - self.normalizer.normalize(actions)) ** 2).sum(-1).mean()
        return bc + self.config.sa_lambda * sa, {"bc_loss": bc.detach(), **info}

    @torch.no_grad()
    def sample_from_cond(self, cond: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        """Deterministic: ``steps``/``temperature``/``generator`` of ``sample`` are ignored."""
        clip = self.config.score.clip_sample
        return self.normalizer.unnormalize(self._predict(cond).clamp(-clip, clip))


__all__ = ["MLPPolicy"]
