"""Spatial (per-frame) VAE: the SD/SDXL ``AutoencoderKL`` architecture, written without diffusers.

GEVRM paper §4.1 "Video spatio-temporal compression": a 2D VAE first reduces each frame by 8×8,
then the causal 3D VAE (``vae3d.py``) compresses time by 4×. Open-Sora v1.2 uses the SDXL VAE
architecture (docs/opensora.md §2.1): ``block_out_channels (128, 256, 512, 512)``, two resnets per level,
GroupNorm(32, eps 1e-6), SiLU, one single-head attention in each mid block, 4 latent channels, and the
hard-coded ``× 0.18215`` latent scaling (not SDXL's 0.13025).

Sub-module names follow diffusers' ``AutoencoderKL`` exactly (``encoder.down_blocks.0.resnets.1.conv2``,
``encoder.mid_block.attentions.0.to_q`` …) so a released checkpoint loads without renaming; a tiny
width (``block_out_channels=(8, 8, 16, 16)``, ``norm_num_groups=4``) trains on a CPU.

    vae = SpatialVAE(VAE2DConfig.tiny())
    z = vae.encode(frames, generator=g)      # (N, 3, H, W) in [-1, 1] -> (N, 4, H/8, W/8), scaled
    x = vae.decode(z)                        # (N, 3, H, W)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class VAE2DConfig:
    """Architecture of the per-frame AutoencoderKL (defaults = the SDXL VAE Open-Sora v1.2 fine-tunes)."""

    in_channels: int = 3
    """Image channels (RGB)."""
    latent_channels: int = 4
    """Channels of the latent (SD family: 4)."""
    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    """Width of each resolution level; ``len - 1`` stride-2 downsamplers, so 4 levels = 8× downsampling."""
    layers_per_block: int = 2
    """ResNet blocks per encoder level (the decoder uses one more, as diffusers does)."""
    norm_num_groups: int = 32
    """GroupNorm groups; must divide every entry of ``block_out_channels``."""
    scaling_factor: float = 0.18215
    """Latent multiplier on encode (Open-Sora hard-codes 0.18215 even for the SDXL VAE)."""
    mid_attention: bool = True
    """Single-head self-attention in the mid blocks (diffusers default)."""
    micro_batch_size: int | None = 4
    """Frames encoded/decoded at once (memory only; results do not depend on it)."""

    def __post_init__(self) -> None:
        self.block_out_channels = tuple(int(c) for c in self.block_out_channels)
        if not self.block_out_channels:
            raise ValueError("block_out_channels: needs at least one level")
        bad = [c for c in self.block_out_channels if c % self.norm_num_groups]
        if bad:
            raise ValueError(f"norm_num_groups={self.norm_num_groups} must divide block_out_channels {bad}")
        if self.layers_per_block < 1:
            raise ValueError(f"layers_per_block={self.layers_per_block} must be >= 1")
        if self.micro_batch_size is not None and self.micro_batch_size < 1:
            raise ValueError(f"micro_batch_size={self.micro_batch_size} must be >= 1 or None")

    @property
    def downsample(self) -> int:
        """Spatial reduction factor (8 for four levels)."""
        return 2 ** (len(self.block_out_channels) - 1)

    @classmethod
    def tiny(cls, **overrides: object) -> VAE2DConfig:
        """A CPU-sized VAE with the same topology (8× downsampling, 4 latent channels)."""
        kw: dict = dict(block_out_channels=(8, 8, 16, 16), layers_per_block=1, norm_num_groups=4)
        kw.update(overrides)
        return cls(**kw)


@dataclass
class DiagonalGaussian:
    """The encoder's posterior: mean and log-variance (clamped to [-30, 20] as in diffusers)."""

    mean: torch.Tensor
    logvar: torch.Tensor
    std: torch.Tensor = field(init=False)

    def __post_init__(self) -> None:
        self.logvar = self.logvar.clamp(-30.0, 20.0)
        self.std = torch.exp(0.5 * self.logvar)

    @classmethod
    def from_moments(cls, moments: torch.Tensor) -> DiagonalGaussian:
        mean, logvar = moments.chunk(2, dim=1)
        return cls(mean, logvar)

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        noise = torch.randn(
            self.mean.shape, generator=generator, device=self.mean.device, dtype=self.mean.dtype
        )
        return self.mean + self.std * noise

    def mode(self) -> torch.Tensor:
        return self.mean

    def kl(self) -> torch.Tensor:
        """KL to N(0, I), summed over all but the batch dim."""
        dims = list(range(1, self.mean.ndim))
        return 0.5 * torch.sum(self.mean**2 + self.std**2 - 1.0 - self.logvar, dim=dims)


class ResnetBlock2D(nn.Module):
    """diffusers ResnetBlock2D without time embedding: GN-SiLU-conv twice plus a (1×1) shortcut."""

    def __init__(self, cin: int, cout: int, groups: int) -> None:
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, cin, eps=1e-6)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, cout, eps=1e-6)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.conv_shortcut = nn.Conv2d(cin, cout, 1) if cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        if self.conv_shortcut is not None:
            x = self.conv_shortcut(x)
        return x + h


class AttnBlock2D(nn.Module):
    """diffusers ``Attention`` as used in the VAE mid block: one head over all H·W positions, residual."""

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.group_norm = nn.GroupNorm(groups, channels, eps=1e-6)
        self.to_q = nn.Linear(channels, channels)
        self.to_k = nn.Linear(channels, channels)
        self.to_v = nn.Linear(channels, channels)
        self.to_out = nn.ModuleList([nn.Linear(channels, channels)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        y = self.group_norm(x).view(n, c, h * w).transpose(1, 2)  # (N, HW, C)
        q, k, v = self.to_q(y), self.to_k(y), self.to_v(y)
        y = F.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None])[:, 0]
        y = self.to_out[0](y).transpose(1, 2).reshape(n, c, h, w)
        return x + y


class MidBlock2D(nn.Module):
    """resnet → attention → resnet (diffusers UNetMidBlock2D with one layer)."""

    def __init__(self, channels: int, groups: int, attention: bool) -> None:
        super().__init__()
        self.resnets = nn.ModuleList([ResnetBlock2D(channels, channels, groups) for _ in range(2)])
        self.attentions = nn.ModuleList([AttnBlock2D(channels, groups)]) if attention else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.resnets[0](x)
        if self.attentions is not None:
            x = self.attentions[0](x)
        return self.resnets[1](x)


class Downsample2D(nn.Module):
    """Stride-2 3×3 conv after asymmetric (0, 1, 0, 1) zero padding (diffusers VAE convention)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, stride=2, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class Upsample2D(nn.Module):
    """Nearest ×2 then a 3×3 conv."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class _Level(nn.Module):
    """One encoder/decoder resolution level: resnets then an optional resampler."""

    def __init__(self, cin: int, cout: int, n: int, groups: int, resample: str | None) -> None:
        super().__init__()
        self.resnets = nn.ModuleList([ResnetBlock2D(cin if i == 0 else cout, cout, groups) for i in range(n)])
        if resample == "down":
            self.downsamplers = nn.ModuleList([Downsample2D(cout)])
        elif resample == "up":
            self.upsamplers = nn.ModuleList([Upsample2D(cout)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for r in self.resnets:
            x = r(x)
        for s in getattr(self, "downsamplers", ()):
            x = s(x)
        for s in getattr(self, "upsamplers", ()):
            x = s(x)
        return x


class Encoder2D(nn.Module):
    def __init__(self, cfg: VAE2DConfig) -> None:
        super().__init__()
        ch, g = cfg.block_out_channels, cfg.norm_num_groups
        self.conv_in = nn.Conv2d(cfg.in_channels, ch[0], 3, padding=1)
        levels, prev = [], ch[0]
        for i, c in enumerate(ch):
            last = i == len(ch) - 1
            levels.append(_Level(prev, c, cfg.layers_per_block, g, None if last else "down"))
            prev = c
        self.down_blocks = nn.ModuleList(levels)
        self.mid_block = MidBlock2D(ch[-1], g, cfg.mid_attention)
        self.conv_norm_out = nn.GroupNorm(g, ch[-1], eps=1e-6)
        self.conv_out = nn.Conv2d(ch[-1], 2 * cfg.latent_channels, 3, padding=1)  # double_z: mean, logvar

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(x)
        for b in self.down_blocks:
            x = b(x)
        x = self.mid_block(x)
        return self.conv_out(F.silu(self.conv_norm_out(x)))


class Decoder2D(nn.Module):
    def __init__(self, cfg: VAE2DConfig) -> None:
        super().__init__()
        ch, g = tuple(reversed(cfg.block_out_channels)), cfg.norm_num_groups
        self.conv_in = nn.Conv2d(cfg.latent_channels, ch[0], 3, padding=1)
        self.mid_block = MidBlock2D(ch[0], g, cfg.mid_attention)
        levels, prev = [], ch[0]
        for i, c in enumerate(ch):
            last = i == len(ch) - 1
            levels.append(_Level(prev, c, cfg.layers_per_block + 1, g, None if last else "up"))
            prev = c
        self.up_blocks = nn.ModuleList(levels)
        self.conv_norm_out = nn.GroupNorm(g, ch[-1], eps=1e-6)
        self.conv_out = nn.Conv2d(ch[-1], cfg.in_channels, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.mid_block(self.conv_in(z))
        for b in self.up_blocks:
            x = b(x)
        return self.conv_out(F.silu(self.conv_norm_out(x)))


class AutoencoderKL(nn.Module):
    """The diffusers-compatible module (``encoder``, ``decoder``, ``quant_conv``, ``post_quant_conv``).

    Works in unscaled latent space; :class:`SpatialVAE` adds the 0.18215 factor and frame batching.
    """

    def __init__(self, cfg: VAE2DConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder2D(cfg)
        self.decoder = Decoder2D(cfg)
        self.quant_conv = nn.Conv2d(2 * cfg.latent_channels, 2 * cfg.latent_channels, 1)
        self.post_quant_conv = nn.Conv2d(cfg.latent_channels, cfg.latent_channels, 1)

    def encode(self, x: torch.Tensor) -> DiagonalGaussian:
        """(N, 3, H, W) in [-1, 1] -> posterior over (N, 4, H/8, W/8) (floor division)."""
        return DiagonalGaussian.from_moments(self.quant_conv(self.encoder(x)))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.post_quant_conv(z))


class SpatialVAE(nn.Module):
    """Open-Sora's ``VideoAutoencoderKL`` wrapper: per-frame AutoencoderKL in ``.module``, scaled latents.

    Accepts images ``(N, 3, H, W)`` or videos ``(B, 3, T, H, W)`` (frames are folded into the batch).
    """

    def __init__(self, cfg: VAE2DConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.module = AutoencoderKL(cfg)

    @property
    def downsample(self) -> int:
        return self.cfg.downsample

    def _chunks(self, x: torch.Tensor) -> list[torch.Tensor]:
        m = self.cfg.micro_batch_size or x.shape[0]
        return list(x.split(m, dim=0))

    def posterior(self, x: torch.Tensor) -> DiagonalGaussian:
        """Images (N, 3, H, W) in [-1, 1] -> the (unscaled) posterior of each, micro-batched."""
        moments = [self.module.encode(chunk) for chunk in self._chunks(x)]
        return DiagonalGaussian(torch.cat([m.mean for m in moments]), torch.cat([m.logvar for m in moments]))

    def scaled_latents(
        self, post: DiagonalGaussian, generator: torch.Generator | None = None, sample: bool = True
    ) -> torch.Tensor:
        """Scaled latents (N, 4, h, w) of per-frame posteriors: a draw (noise taken micro-batch by
        micro-batch, as :meth:`encode` always has) or the mean. Lets a caller that caches frames'
        posteriors (`gevrm encode`) draw exactly what encoding the pixels again would."""
        if not sample:
            return post.mode() * self.cfg.scaling_factor
        m = self.cfg.micro_batch_size or post.mean.shape[0]
        draws = [
            DiagonalGaussian(mean, logvar).sample(generator)
            for mean, logvar in zip(post.mean.split(m), post.logvar.split(m), strict=True)
        ]
        return torch.cat(draws) * self.cfg.scaling_factor

    def encode(
        self, x: torch.Tensor, generator: torch.Generator | None = None, sample: bool = True
    ) -> torch.Tensor:
        """Pixels in [-1, 1] -> scaled latents. ``sample=False`` returns the posterior mean."""
        video = x.ndim == 5
        if video:
            b, c, t, h, w = x.shape
            x = x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)  # (B·T, 3, H, W)
        z = self.scaled_latents(self.posterior(x), generator, sample)
        if video:
            z = z.view(b, t, *z.shape[1:]).permute(0, 2, 1, 3, 4)  # (B, 4, T, h, w)
        return z

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Scaled latents -> pixels (unclamped, nominally [-1, 1])."""
        video = z.ndim == 5
        if video:
            b, c, t, h, w = z.shape
            z = z.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)
        x = torch.cat([self.module.decode(chunk / self.cfg.scaling_factor) for chunk in self._chunks(z)])
        if video:
            x = x.view(b, t, *x.shape[1:]).permute(0, 2, 1, 3, 4)  # (B, 3, T, H, W)
        return x
