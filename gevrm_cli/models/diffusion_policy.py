"""Goal-guided diffusion policy π_φ(a | z, ẑ): DDPM with ε-prediction over action chunks.

GEVRM paper §4.2, Eqs. 4–6, with the constants of jaxrl_m's ``GCDDPMBCAgent`` that GEVRM's appendix
reproduces (bridge_policy.md B.2): cosine β schedule with 20 steps; score network = learnable
Fourier time features (32) → MLP(64, 32), concatenated with [z, ẑ] and the flattened noisy chunk,
into an MLP-ResNet (3 blocks, hidden 256, dropout 0.1, LayerNorm); the loss sums the squared error
over action dimensions and averages over batch and chunk; the sampler clips to ±2 after every
reverse step. Deviation: z and ẑ come from two encoders (late fusion) as in the paper, not
jaxrl_m's early-fused single encoder.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from gevrm_cli.models.policy_base import GoalConditionedPolicy, MLPResNet, PolicyModelConfig, ScoreNetConfig


def cosine_beta_schedule(steps: int, s: float = 0.008) -> torch.Tensor:
    """β_k = clip(1 − ᾱ(t_{k+1}) / ᾱ(t_k), 0, 0.999), ᾱ(t) = cos²((t + s)/(1 + s) · π/2) (Nichol & Dhariwal)."""
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    return torch.clip(1 - abar[1:] / abar[:-1], 0.0, 0.999)


def linear_beta_schedule(steps: int) -> torch.Tensor:
    return torch.linspace(1e-4, 2e-2, steps, dtype=torch.float64)


class FourierFeatures(nn.Module):
    """Learnable Fourier features of the integer diffusion index: [cos 2πtWᵀ, sin 2πtWᵀ] (jaxrl_m)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim // 2, 1) * 0.2)  # init N(0, 0.2)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        f = 2 * math.pi * t.float().view(-1, 1) @ self.weight.t()  # (B, dim/2)
        return torch.cat([torch.cos(f), torch.sin(f)], dim=-1)


class ScoreNetwork(nn.Module):
    """ε̂(cond, x_k, k): cond (B, C), x (B, H, A), k (B,) long → (B, H, A)."""

    def __init__(self, cond_dim: int, horizon: int, action_dim: int, cfg: ScoreNetConfig) -> None:
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.time = FourierFeatures(cfg.time_dim)
        self.time_mlp = nn.Sequential(
            nn.Linear(cfg.time_dim, 2 * cfg.time_dim), nn.SiLU(), nn.Linear(2 * cfg.time_dim, cfg.time_dim)
        )
        nn.init.xavier_uniform_(self.time_mlp[0].weight)
        self.net = MLPResNet(cfg.time_dim + cond_dim + horizon * action_dim, horizon * action_dim, cfg)

    def forward(self, cond: torch.Tensor, x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        h = torch.cat([self.time_mlp(self.time(k)), cond, x.reshape(b, -1)], dim=-1)  # (B, T + C + H·A)
        return self.net(h).view(b, self.horizon, self.action_dim)


class DiffusionPolicy(GoalConditionedPolicy):
    """GEVRM's goal-guided diffusion policy (encoders + state alignment + DDPM head)."""

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        sc = config.score
        self.score = ScoreNetwork(2 * self.feature_dim, config.horizon, config.action_dim, sc)
        betas = (
            cosine_beta_schedule(sc.diffusion_steps)
            if sc.beta_schedule == "cosine"
            else linear_beta_schedule(sc.diffusion_steps)
        )
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alpha_bars", torch.cumprod(1 - betas, 0).float(), persistent=False)

    def forward(
        self, obs: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """J = J_φ + λ J_ψ (Eq. 5) for a batch; obs/goal (B, 3, S, S), actions (B, H, A) raw."""
        self._check(obs, goal, actions)
        z, z_hat = self.encode(obs, goal)
        sa, info = self.alignment_loss(z, z_hat)
        a = self.normalizer.normalize(actions)
        cond = torch.cat([z, z_hat], dim=1)
        n = self.config.score.noise_samples
        if n > 1:  # n (k, ε) draws per sample on the same features: the encoder runs once
            a, cond = a.repeat(n, 1, 1), cond.repeat(n, 1)
        b = a.shape[0]
        k = torch.randint(0, self.config.score.diffusion_steps, (b,), device=a.device)
        eps = torch.randn_like(a)
        abar = self.alpha_bars[k].view(b, 1, 1)
        x_k = abar.sqrt() * a + (1 - abar).sqrt() * eps  # forward process q(a_k | a_0)
        eps_hat = self.score(cond, x_k, k)
        bc = ((eps_hat - eps) ** 2).sum(-1).mean()  # J_φ (Eq. 4): sum over action dims, mean over B, H
        loss = bc + self.config.sa_lambda * sa
        return loss, {"bc_loss": bc.detach(), **info}

    def _schedule(self, steps: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(timesteps, betas, alpha_bars) for ``steps`` reverse steps; fewer than K respaces ᾱ (Nichol & Dhariwal §4)."""
        K = self.config.score.diffusion_steps
        if steps is None or steps >= K:
            return torch.arange(K, device=self.betas.device), self.betas, self.alpha_bars
        if steps < 1:
            raise ValueError(f"sampling steps={steps}: must be >= 1")
        ts = torch.linspace(0, K - 1, steps, device=self.betas.device).round().long().unique()
        abar = self.alpha_bars[ts]
        prev = torch.cat([abar.new_ones(1), abar[:-1]])
        return ts, (1 - abar / prev).clamp(max=0.999), abar

    @torch.no_grad()
    def sample_from_features(
        self,
        z: torch.Tensor,
        z_hat: torch.Tensor,
        steps: int | None = None,
        temperature: float = 1.0,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """``generator``: one for the batch, or one per row (a row's noise then does not depend on the
        other rows, so a batched evaluation samples what one-row calls would)."""
        cfg = self.config
        cond = torch.cat([z, z_hat], dim=1)
        b = cond.shape[0]
        shape = (b, cfg.horizon, cfg.action_dim)
        if isinstance(generator, Sequence):
            if len(generator) != b:
                raise ValueError(f"{len(generator)} generators for a batch of {b}")
            rows = list(generator)

            def noise() -> torch.Tensor:
                return torch.cat(
                    [torch.randn((1, *shape[1:]), generator=g, device=g.device).to(cond.device) for g in rows]
                )
        else:
            gdev = generator.device if generator is not None else cond.device

            def noise() -> torch.Tensor:
                return torch.randn(shape, generator=generator, device=gdev).to(cond.device)

        ts, betas, abars = self._schedule(steps)
        x = noise()
        clip = cfg.score.clip_sample
        x0_clip = cfg.score.clip_target == "x0"
        for i in range(len(ts) - 1, -1, -1):
            k = ts[i].expand(b)
            alpha, beta, abar = 1 - betas[i], betas[i], abars[i]
            eps_hat = self.score(cond, x, k)
            if x0_clip:  # DDPM posterior q(x_{k-1} | x_k, x̂_0) with x̂_0 clipped (Ho et al. 2020, Eq. 7)
                abar_prev = abars[i - 1] if i > 0 else abar.new_ones(())
                x0 = ((x - (1 - abar).sqrt() * eps_hat) / abar.sqrt()).clamp(-clip, clip)
                x = (abar_prev.sqrt() * beta * x0 + alpha.sqrt() * (1 - abar_prev) * x) / (1 - abar)
                if i > 0 and temperature > 0:
                    x = x + ((1 - abar_prev) / (1 - abar) * beta).sqrt() * temperature * noise()
                continue
            x = (x - (1 - alpha) / (1 - abar).sqrt() * eps_hat) / alpha.sqrt()
            if i > 0 and temperature > 0:
                x = x + beta.sqrt() * temperature * noise()
            x = x.clamp(-clip, clip)  # jaxrl_m clip_sampler: every step, to ±2
        return self.normalizer.unnormalize(x)


__all__ = [
    "DiffusionPolicy",
    "FourierFeatures",
    "ScoreNetwork",
    "cosine_beta_schedule",
    "linear_beta_schedule",
]
