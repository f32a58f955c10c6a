"""Rectified flow (Open-Sora v1.2 RFLOW): training loss and the Euler sampler with text-only CFG.

GEVRM paper §4.1 "we fine-tune robot behavior planner with Rectified Flow" (Liu et al. 2022; SD3's
logit-normal timesteps and resolution shift). Convention (docs/opensora.md §3.1): t ∈ [0, 1000] is the
noise level, ``x_t = (1 - t/1000)·x0 + (t/1000)·ε`` and the model predicts the velocity
``v = x0 - ε``; sampling integrates from t = 1000 down to 0 with ``z += v̂·Δ``.

Deliberate deviation (docs/opensora.md §3.2 pitfall): upstream's timestep transform uses
``num_frames // 17 * 5`` "latent frames", which is 0 for 2..16 pixel frames, so r = 0 and every
timestep collapses to 0 (training sees clean inputs, sampling returns the initial noise). We use the
TRUE latent length ``x.shape[2]``, which equals upstream's value for multiples of 17 (17 -> 5, 51 -> 15)
and for images (1 -> 1).

Second deliberate deviation: the transformed timestep is clamped to [0, 1000]. Upstream computes
the same transform in fp32 without a clamp; at t = 1000 rounding can give 1000.0001 (e.g. 17 frames
at 64 px), and its sampler then treats that step's frames as not yet active: the first update is
skipped and frames that should be generated are re-noised (final latents about 70 % apart on a
random model). The clamp keeps t = 1000 exactly pure noise, which is the intended maths. Both
deviations are listed in ``SAMPLER_DEVIATIONS``, which `gevrm generate` records in its output.

    flow = RectifiedFlow(FlowConfig())
    loss = flow.training_losses(model, x0, y, y_mask, fps=fps, x_mask=mask, generator=g).mean()
    z = flow.sample(model, noise, y, y_mask, fps=fps, steps=30, cfg_scale=7.0,
                    cond_latents=ref, cond_mask=mask, generator=g)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

PLANNER_NUM_TIMESTEPS = 1000


def randn_rows(
    shape: Sequence[int],
    generator: torch.Generator | Sequence[torch.Generator] | None,
    device: torch.device,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """``torch.randn(shape)`` from one generator, or row by row from one generator per row (row i is
    then what a one-row draw from generator i gives, whatever the other rows are)."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(tuple(shape), generator=generator, device=device, dtype=dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}")
    rows = [torch.randn((1, *shape[1:]), generator=g, device=device, dtype=dtype) for g in generator]
    return torch.cat(rows)


SAMPLER_DEVIATIONS = (
    "timestep transform uses the true latent length x.shape[2] (upstream: num_frames // 17 * 5, 0 for 2-16 frames)",
    "transformed t clamped to [0, 1000] (upstream fp32 can give 1000.0001, skip the first update and re-noise frames)",
)
"""How this sampler departs from Open-Sora v1.2's (module docstring); recorded in generate outputs."""


@dataclass
class FlowConfig:
    """Rectified-flow scheduler (defaults = Open-Sora v1.2 training config, GEVRM Tab. "Scheduler")."""

    num_timesteps: int = PLANNER_NUM_TIMESTEPS
    """Time scale the model sees (t ∈ [0, num_timesteps])."""
    sample_method: Literal["logit-normal", "uniform"] = "logit-normal"
    """Training timestep distribution."""
    loc: float = 0.0
    """Mean of the logit-normal's normal."""
    scale: float = 1.0
    """Std of the logit-normal's normal."""
    use_timestep_transform: bool = True
    """SD3-style shift towards noise for bigger/longer latents."""
    transform_scale: float = 1.0
    """Extra multiplier on the shift ratio."""
    input_sq_size: int = 512
    """Reference pixel side of the shift (r_spatial = sqrt(H·W) / 512)."""
    num_sampling_steps: int = 50
    """Euler steps at inference. 50, not Open-Sora's 30 (its v1.2 sample config): GEVRM's test-time
    table lists 50 sampling steps, and the planner defaults reproduce the paper; pass
    ``--steps 30`` (or ``flow.num_sampling_steps``) for Open-Sora's sampler setting."""
    cfg_scale: float = 7.0
    """Text classifier-free guidance at inference (Open-Sora v1.2: 7)."""

    def __post_init__(self) -> None:
        if self.num_timesteps < 1:
            raise ValueError(f"num_timesteps={self.num_timesteps} must be >= 1")
        if self.sample_method not in ("logit-normal", "uniform"):
            raise ValueError(f"sample_method={self.sample_method!r} must be 'logit-normal' or 'uniform'")
        if self.scale <= 0 or self.transform_scale <= 0:
            raise ValueError(f"scale={self.scale}, transform_scale={self.transform_scale} must be > 0")
        if self.num_sampling_steps < 1:
            raise ValueError(f"num_sampling_steps={self.num_sampling_steps} must be >= 1")


def timestep_transform(
    t: torch.Tensor,
    latent_frames: int,
    pixel_size: tuple[int, int],
    num_timesteps: int = PLANNER_NUM_TIMESTEPS,
    scale: float = 1.0,
    input_sq_size: int = 512,
) -> torch.Tensor:
    """Shift t towards noise: ``s' = r·s / (1 + (r - 1)·s)``, ``r = sqrt(HW/512²)·sqrt(T_lat)·scale``.

    ``latent_frames`` is the true latent length (see module docstring for the upstream bug).
    """
    if latent_frames < 1:
        raise ValueError(f"latent_frames={latent_frames} must be >= 1")
    h, w = pixel_size
    r = (h * w) ** 0.5 / input_sq_size * latent_frames**0.5 * scale
    s = t / num_timesteps
    # clamp: at s = 1 float rounding gives 1000.0005, which would drop edit-ratio-1 frames at step 0
    return (num_timesteps * (r * s / (1 + (r - 1) * s))).clamp(0.0, num_timesteps)


class RectifiedFlow:
    """Stateless helper around an STDiT3-like model ``model(x, t, y, y_mask, fps, x_mask, pixel_size, y_drop)``."""

    def __init__(self, cfg: FlowConfig, spatial_downsample: int = 8) -> None:
        self.cfg = cfg
        self.spatial_downsample = spatial_downsample

    # ---------------------------------------------------------------- helpers
    def _pixel_size(self, x: torch.Tensor, pixel_size: tuple[int, int] | None) -> tuple[int, int]:
        if pixel_size is not None:
            return pixel_size
        return (x.shape[-2] * self.spatial_downsample, x.shape[-1] * self.spatial_downsample)

    def transform(
        self, t: torch.Tensor, x: torch.Tensor, pixel_size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        if not self.cfg.use_timestep_transform:
            return t
        return timestep_transform(
            t,
            latent_frames=x.shape[2],
            pixel_size=self._pixel_size(x, pixel_size),
            num_timesteps=self.cfg.num_timesteps,
            scale=self.cfg.transform_scale,
            input_sq_size=self.cfg.input_sq_size,
        )

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        s = (t / self.cfg.num_timesteps).to(x0.dtype).view(-1, *([1] * (x0.ndim - 1)))
        return (1 - s) * x0 + s * noise

    def sample_timesteps(
        self, n: int, generator: torch.Generator | None, device: torch.device
    ) -> torch.Tensor:
        if self.cfg.sample_method == "logit-normal":
            u = torch.randn(n, generator=generator, device=device) * self.cfg.scale + self.cfg.loc
            return torch.sigmoid(u) * self.cfg.num_timesteps
        return torch.rand(n, generator=generator, device=device) * self.cfg.num_timesteps

    # ---------------------------------------------------------------- training
    def training_losses(
        self,
        model: nn.Module,
        x0: torch.Tensor,
        y: torch.Tensor,
        y_mask: torch.Tensor,
        fps: torch.Tensor,
        x_mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        pixel_size: tuple[int, int] | None = None,
        dropout_prob: float | None = None,
        t: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-sample velocity MSE (B,), averaged over generated frames only; call ``.mean()``.

        ``x_mask`` (B, T) True = generated (noised, in the loss); False frames stay clean (x0) and are
        excluded. Caption dropout probability defaults to ``model.cfg.class_dropout_prob``; it is
        applied only when ``model.training``. ``t`` overrides the sampled timesteps (tests).
        """
        b, dev = x0.shape[0], x0.device
        if t is None:
            t = self.transform(self.sample_timesteps(b, generator, dev), x0, pixel_size)
        noise = torch.randn(x0.shape, generator=generator, device=dev, dtype=x0.dtype)
        x_t = self.add_noise(x0, noise, t)
        if x_mask is not None:
            x_mask = x_mask.to(dev, torch.bool)
            x_t = torch.where(x_mask[:, None, :, None, None], x_t, x0)
        p = (
            dropout_prob
            if dropout_prob is not None
            else getattr(getattr(model, "cfg", None), "class_dropout_prob", 0.0)
        )
        y_drop = None
        if model.training and p > 0:
            y_drop = torch.rand(b, generator=generator, device=dev) < p
        pred = model(x_t, t, y, y_mask, fps=fps, x_mask=x_mask, pixel_size=pixel_size, y_drop=y_drop)
        v_hat = pred[:, : x0.shape[1]].float()
        err = (v_hat - (x0 - noise).float()) ** 2  # (B, C, T, H, W)
        if x_mask is None:
            return err.mean(dim=(1, 2, 3, 4))
        per_frame = err.mean(dim=(1, 3, 4))  # (B, T): mean over C·H·W
        m = x_mask.float()
        return (per_frame * m).sum(1) / m.sum(1).clamp_min(1.0)

    # ---------------------------------------------------------------- sampling
    def timesteps(
        self, steps: int, z: torch.Tensor, pixel_size: tuple[int, int] | None = None
    ) -> list[torch.Tensor]:
        """``t_i = (1 - i/N)·1000`` for i = 0..N-1, each transformed; returns (1,) tensors."""
        n = self.cfg.num_timesteps
        ts = [torch.tensor([(1.0 - i / steps) * n], device=z.device) for i in range(steps)]
        return [self.transform(t, z, pixel_size) for t in ts]

    @torch.no_grad()
    def sample(
        self,
        model: nn.Module,
        z: torch.Tensor,
        y: torch.Tensor,
        y_mask: torch.Tensor,
        fps: torch.Tensor,
        steps: int | None = None,
        cfg_scale: float | None = None,
        cond_latents: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        y_null: torch.Tensor | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        pixel_size: tuple[int, int] | None = None,
        on_step: Callable[[int, int], None] | None = None,
    ) -> torch.Tensor:
        """Euler-integrate from the noise ``z`` (B, C, T, H, W) to t = 0.

        Args:
            cond_latents: clean latents (B, C, T, H, W) (only frames with cond_mask < 1 are read).
            cond_mask: (B, T) float "edit ratio": 1 = generate, 0 = keep the reference frame,
                0 < e < 1 = SDEdit-style partial regeneration (frame joins once t <= e·1000).
            y_null: null caption (B, L, C); default ``model.null_caption``. CFG is on text only:
                ``v = v_null + cfg·(v_cond - v_null)``; ``cfg_scale == 1`` skips the null pass.
            on_step: called as ``on_step(done, steps)`` after each Euler step (the caller's
                progress display; the model itself reports nothing).
            generator: one, or one per row (``randn_rows``) for the noise of partially edited frames.
        """
        steps = steps or self.cfg.num_sampling_steps
        cfg_scale = self.cfg.cfg_scale if cfg_scale is None else cfg_scale
        b, n = z.shape[0], self.cfg.num_timesteps
        if y.ndim == 4:
            y = y[:, 0]
        if cfg_scale != 1.0 and y_null is None:
            y_null = model.null_caption(b, y.shape[1]).to(y)
        ts = self.timesteps(steps, z, pixel_size)

        z = z.clone()
        x0 = None
        if cond_mask is not None:
            cond_mask = cond_mask.to(z.device, torch.float32)
            if cond_latents is None:
                raise ValueError("cond_mask given without cond_latents")
            keep = (cond_mask < 1)[:, None, :, None, None]
            z = torch.where(keep, cond_latents.to(z.dtype), z)
            noise_added = cond_mask == 1
        for i, t in enumerate(ts):
            tb = t.expand(b)
            x_mask = None
            if cond_mask is not None:
                x0 = z.clone()
                active = cond_mask * n >= tb[:, None]  # (B, T)
                just_on = active & ~noise_added
                if just_on.any():  # a partially-edited frame joins: noise it to level t
                    fresh = randn_rows(z.shape, generator, z.device, z.dtype)
                    z = torch.where(just_on[:, None, :, None, None], self.add_noise(x0, fresh, tb), x0)
                noise_added = active
                x_mask = active
            if cfg_scale == 1.0:
                v = model(z, tb, y, y_mask, fps=fps, x_mask=x_mask, pixel_size=pixel_size)[:, : z.shape[1]]
            else:
                xm2 = x_mask.repeat(2, 1) if x_mask is not None else None
                fps2 = fps.repeat(2) if torch.is_tensor(fps) and fps.numel() > 1 else fps
                out = model(
                    torch.cat([z, z]), tb.repeat(2), torch.cat([y, y_null]), y_mask,
                    fps=fps2, x_mask=xm2, pixel_size=pixel_size,
                )[:, : z.shape[1]]  # fmt: skip
                v_cond, v_null = out.chunk(2)
                v = v_null + cfg_scale * (v_cond - v_null)
            dt = (t - ts[i + 1]) / n if i + 1 < len(ts) else t / n  # last step lands exactly on t = 0
            z = z + v.to(z.dtype) * dt.to(z.dtype)
            if cond_mask is not None:
                z = torch.where(x_mask[:, None, :, None, None], z, x0)  # re-impose clean frames
            if on_step is not None:
                on_step(i + 1, len(ts))
        return z
