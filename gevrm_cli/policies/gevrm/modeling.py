"""GEVRM's goal-guided diffusion policy π_φ(a | z, ẑ): DDPM with ε-prediction over action chunks.

GEVRM paper §4.2, Eqs. 4–6, with the constants of jaxrl_m's ``GCDDPMBCAgent`` that GEVRM's appendix
reproduces (docs/bridge_policy.md §2.2): cosine β schedule with 20 steps; score network = learnable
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

from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.networks import GoalConditionedPolicy, MLPResNet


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

    def prepared(self, cond: torch.Tensor, ks: torch.Tensor):
        """ε̂(x, i) for the reverse steps ``ks`` with what does not change between them computed once.

        The first layer is linear in [time features, cond, x], so its cond and time parts are
        precomputed for the whole denoising loop; the result equals ``forward`` up to float
        summation order. Why: at batch 1 the sampler is dominated by per-call overhead (20 steps per
        query, every control step), and this halves its work.
        """
        b, t_dim, c_dim = cond.shape[0], self.time.weight.shape[0] * 2, cond.shape[1]
        w, bias = self.net.inp.weight, self.net.inp.bias
        w_t, w_c, w_x = w[:, :t_dim], w[:, t_dim : t_dim + c_dim], w[:, t_dim + c_dim :]
        base_c = cond @ w_c.t() + bias  # (B, h)
        base_t = self.time_mlp(self.time(ks)) @ w_t.t()  # (S, h)

        def eps(x: torch.Tensor, i: int) -> torch.Tensor:
            h = base_c + base_t[i] + x.reshape(b, -1) @ w_x.t()
            for block in self.net.blocks:
                h = h + block(h)
            return self.net.out(torch.nn.functional.silu(h)).view(b, self.horizon, self.action_dim)

        return eps


class DiffusionPolicy(GoalConditionedPolicy):
    """GEVRM's goal-guided diffusion policy (encoders + state alignment + DDPM head)."""

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        sc = config.score
        self.score = ScoreNetwork(self.cond_dim, config.horizon, config.action_dim, sc)
        betas = (
            cosine_beta_schedule(sc.diffusion_steps)
            if sc.beta_schedule == "cosine"
            else linear_beta_schedule(sc.diffusion_steps)
        )
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alpha_bars", torch.cumprod(1 - betas, 0).float(), persistent=False)

    def forward(
        self,
        obs: torch.Tensor,
        goal: torch.Tensor,
        actions: torch.Tensor,
        lowdim: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """J = J_φ + λ J_ψ (Eq. 5) for a batch; obs/goal (B, 3, S, S), actions (B, H, A) raw, wrist
        (B, 3, w, w) for a policy with ``wrist_camera``."""
        cond, sa, info = self.training_condition(obs, goal, actions, lowdim, wrist)
        a = self.normalizer.normalize(actions)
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
    def sample_from_cond(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        temperature: float = 1.0,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """``generator``: one for the batch, or one per row (a row's noise then does not depend on the
        other rows, so a batched evaluation samples what one-row calls would)."""
        cfg = self.config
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
        if isinstance(self.score, ScoreNetwork):
            eps_at = self.score.prepared(cond, ts)
        else:  # any other ε̂(cond, x, k) module (tests swap in analytic denoisers)

            def eps_at(x: torch.Tensor, i: int) -> torch.Tensor:
                return self.score(cond, x, ts[i].expand(b))

        # per-step coefficients as Python floats: no scalar tensor ops inside the loop
        beta_l, abar_l = betas.double().tolist(), abars.double().tolist()
        for i in range(len(ts) - 1, -1, -1):
            beta, abar = beta_l[i], abar_l[i]
            alpha = 1 - beta
            eps_hat = eps_at(x, i)
            if x0_clip:  # DDPM posterior q(x_{k-1} | x_k, x̂_0) with x̂_0 clipped (Ho et al. 2020, Eq. 7)
                abar_prev = abar_l[i - 1] if i > 0 else 1.0
                x0 = ((x - math.sqrt(1 - abar) * eps_hat) / math.sqrt(abar)).clamp(-clip, clip)
                x = (math.sqrt(abar_prev) * beta * x0 + math.sqrt(alpha) * (1 - abar_prev) * x) / (1 - abar)
                if i > 0 and temperature > 0:
                    x = x + math.sqrt((1 - abar_prev) / (1 - abar) * beta) * temperature * noise()
                continue
            x = (x - (1 - alpha) / math.sqrt(1 - abar) * eps_hat) / math.sqrt(alpha)
            if i > 0 and temperature > 0:
                x = x + math.sqrt(beta) * temperature * noise()
            x = x.clamp(-clip, clip)  # jaxrl_m clip_sampler: every step, to ±2
        return self.normalizer.unnormalize(x)


__all__ = [
    "DiffusionPolicy",
    "FourierFeatures",
    "ScoreNetwork",
    "cosine_beta_schedule",
    "linear_beta_schedule",
]
