"""Bridge training augmentations for the goal-guided policy (torch, batched; one parameter draw per
sample shared by its observation and goal images)."""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F

from gevrm_cli.policies.gevrm.configuration import LOWDIM_DIMS, PolicyModelConfig


@dataclasses.dataclass
class AugmentConfig:
    """Bridge training augmentations, identical for obs and goal (docs/bridge_policy.md §2.1)."""

    enabled: bool = True
    """Apply augmentations during training."""
    crop_scale: tuple[float, float] = (0.8, 1.0)
    """Area fraction of the random resized crop."""
    crop_ratio: tuple[float, float] = (0.9, 1.1)
    """Aspect ratio range of the crop (log-uniform)."""
    brightness: float = 0.2
    """Additive brightness delta in [-b, b]."""
    contrast: tuple[float, float] = (0.8, 1.2)
    """Contrast factor range."""
    saturation: tuple[float, float] = (0.8, 1.2)
    """Saturation factor range."""
    hue: float = 0.1
    """Hue shift in [-h, h] (fraction of a full turn)."""
    lowdim_noise: float = 0.0
    """Gaussian noise on the lowdim inputs, in units of each input's dataset std (robomimic-style
    observation noise; the task one-hot stays exact)."""


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]).expand_as(x)


def _rotate_hue(x: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Rotate chroma in YIQ space by 2π·delta (a cheap hue shift; TF's random_hue goes through HSV)."""
    m = x.new_tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    yiq = torch.einsum("ij,bjhw->bihw", m, x)
    a = 2 * math.pi * delta.view(-1, 1, 1)
    cos, sin = torch.cos(a), torch.sin(a)
    i, q = yiq[:, 1], yiq[:, 2]
    yiq = torch.stack([yiq[:, 0], cos * i - sin * q, sin * i + cos * q], dim=1)
    return torch.einsum("ij,bjhw->bihw", torch.linalg.inv(m), yiq)


def augment_pair(
    obs: torch.Tensor, goal: torch.Tensor, cfg: AugmentConfig, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bridge augmentations on float (B, 3, H, W) in [0, 1]; obs[b] and goal[b] get the same parameters
    (see :func:`augment_views`)."""
    out = augment_views(obs, goal, cfg=cfg, generator=generator)
    return out[0], out[1]


def augment_views(
    *views: torch.Tensor, cfg: AugmentConfig, generator: torch.Generator | None = None
) -> list[torch.Tensor]:
    """Bridge augmentations on float (B, 3, H, W) views in [0, 1]; row b of every view gets the same
    parameters (one view: an image augmented alone, such as the wrist camera's).

    Order as bridge's augment_order: crop → brightness → contrast → saturation → hue, each followed by
    a clip to [0, 1]. Draws come from ``generator`` (default: torch's global generator, which the
    trainer seeds per rank and restores on resume).
    """
    b, n = views[0].shape[0], len(views)
    dev = views[0].device

    def u(lo: float, hi: float) -> torch.Tensor:
        gdev = generator.device if generator is not None else dev
        return (torch.rand(b, generator=generator, device=gdev) * (hi - lo) + lo).to(dev)

    x = torch.cat(views, dim=0)  # (nB, 3, H, W): rows b, B + b, ... share parameters
    s = u(*cfg.crop_scale)
    r = torch.exp(u(math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1])))
    h, w = torch.sqrt(s / r).clamp(max=1.0), torch.sqrt(s * r).clamp(max=1.0)
    y0, x0 = u(0, 1) * (1 - h), u(0, 1) * (1 - w)
    theta = torch.zeros(b, 2, 3, device=dev, dtype=x.dtype)
    theta[:, 0, 0], theta[:, 0, 2] = w, 2 * x0 + w - 1
    theta[:, 1, 1], theta[:, 1, 2] = h, 2 * y0 + h - 1
    theta = theta.repeat(n, 1, 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False).clamp(0, 1)

    def rep(v: torch.Tensor) -> torch.Tensor:
        return v.repeat(n).view(-1, 1, 1, 1)

    x = (x + rep(u(-cfg.brightness, cfg.brightness))).clamp(0, 1)
    mean = x.mean(dim=(2, 3), keepdim=True)
    x = ((x - mean) * rep(u(*cfg.contrast)) + mean).clamp(0, 1)
    gray = _gray(x)
    x = (gray + (x - gray) * rep(u(*cfg.saturation))).clamp(0, 1)
    x = _rotate_hue(x, u(-cfg.hue, cfg.hue).repeat(n)).clamp(0, 1)
    return list(x.split(b))


__all__ = ["AugmentConfig", "augment_pair", "augment_views"]


def lowdim_noise_scale(cfg: PolicyModelConfig, lowdim: torch.Tensor) -> torch.Tensor:
    """Per-dimension std of the lowdim vector (``cfg.lowdim_std``), 0 on the task one-hot: observation
    noise must not change the task."""
    std = torch.tensor(cfg.lowdim_std or [1.0] * lowdim.shape[-1], dtype=lowdim.dtype, device=lowdim.device)
    at = 0
    for key in cfg.lowdim:
        width = LOWDIM_DIMS[key]
        if key == "task":
            std[at : at + width] = 0.0
        elif key == "target_offset":  # the has-a-target flag is part of the task
            std[at + 3] = 0.0
        at += width
    return std
