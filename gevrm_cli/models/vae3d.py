"""Open-Sora v1.2 temporal VAE (causal 3D convs, 4× in time) and the spatial+temporal ``VideoAutoencoder``.

GEVRM paper §4.1: "compress the original pixel space with 2D VAE, and then further compress it with
3D VAE … Causal 3D convolutional layers … each frame's output is contingent solely on its antecedent
frames". Architecture as docs/opensora.md §2.1 (``VAE_Temporal_SD``: filters 128, 4 res blocks per level,
multipliers (1, 2, 2, 4), temporal downsampling after levels 1 and 2), chunking and normalisation as
§2.2 (17-frame micro chunks, per-channel ``shift``/``scale``). Module names match the released
``OpenSoraVAE_V1_2`` state dict (``temporal_vae.encoder.block_res_blocks.1.0.conv3.conv.weight`` …).

Normalisation (switchable): upstream applies ``nn.GroupNorm`` to the whole (B, C, T, H, W) chunk, so
normalisation statistics mix all frames of a chunk and frame t's latent depends (weakly) on later
frames. ``TemporalVAEConfig.causal_norm=False`` (the default) does the same, so Open-Sora's released
weights compute what they compute in Open-Sora (with per-frame statistics they load without error
but encode 75 % and decode 144 % off). ``causal_norm=True`` applies the same GroupNorm parameters per
frame, which makes the VAE exactly causal: a legal prefix of a clip encodes to the same latents as
the full clip. The CPU-sized ``VideoVAEConfig.tiny()`` and the mini-CALVIN recipes, trained from
scratch, use it (their condition frames then encode alone exactly as inside the clip).

Frame arithmetic (docs/opensora.md §2.2): ``latent_frames(T) = 5·(T // 17) + ceil((T % 17) / 4)``:
51 -> 15, 17 -> 5, 1 -> 1. A pixel count is *legal* when every 17-frame chunk holds 1 + 4k frames
(``T % 17`` is 0 or ≡ 1 mod 4): then frame 0 of each chunk gets its own latent, like an image.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.vae2d import DiagonalGaussian, SpatialVAE, VAE2DConfig

MICRO_FRAME_SIZE = 17  # pixel frames per temporal chunk (Open-Sora v1.2, GEVRM test table)
TIME_DOWNSAMPLE = 4  # 2 ** sum(temporal_downsample)

# Per-channel latent normalisation of Open-Sora v1.2 (docs/opensora.md §2.2): z_model = (z - shift) / scale.
OPENSORA_SHIFT = (-0.10, 0.34, 0.27, 0.98)
OPENSORA_SCALE = (3.85, 2.32, 2.33, 3.06)


# ---------------------------------------------------------------------------------------- frame arithmetic


def latent_frames(num_frames: int, micro_frame_size: int = MICRO_FRAME_SIZE) -> int:
    """Latent length of a ``num_frames`` pixel clip (Open-Sora ``get_latent_size``)."""
    if num_frames < 1:
        raise ConfigError("num_frames", num_frames, "must be >= 1")
    full, rest = divmod(num_frames, micro_frame_size)
    per_chunk = math.ceil(micro_frame_size / TIME_DOWNSAMPLE)
    return per_chunk * full + math.ceil(rest / TIME_DOWNSAMPLE)


def is_legal_frame_count(num_frames: int, micro_frame_size: int = MICRO_FRAME_SIZE) -> bool:
    """True when every chunk has 1 + 4k frames (so prefixes of legal length encode consistently)."""
    if num_frames < 1:
        return False
    rest = num_frames % micro_frame_size
    return rest == 0 or rest % TIME_DOWNSAMPLE == 1


def nearest_legal_frame_count(num_frames: int, micro_frame_size: int = MICRO_FRAME_SIZE) -> int:
    """The closest legal count (ties go to the smaller one; never below 1)."""
    for d in range(0, micro_frame_size + TIME_DOWNSAMPLE + 1):
        for cand in (num_frames - d, num_frames + d):
            if cand >= 1 and is_legal_frame_count(cand, micro_frame_size):
                return cand
    return 1  # unreachable for micro_frame_size >= 1


def check_frame_count(
    num_frames: int, what: str = "num_frames", micro_frame_size: int = MICRO_FRAME_SIZE
) -> int:
    """Raise a one-line ConfigError naming the nearest legal count; return the latent length."""
    if not is_legal_frame_count(num_frames, micro_frame_size):
        near = nearest_legal_frame_count(num_frames, micro_frame_size)
        raise ConfigError(
            what,
            num_frames,
            f"not a legal frame count (each {micro_frame_size}-frame chunk must hold 1+4k frames); "
            f"nearest legal count is {near}",
        )
    return latent_frames(num_frames, micro_frame_size)


# ---------------------------------------------------------------------------------------- config


@dataclass
class TemporalVAEConfig:
    """Architecture of the causal temporal VAE (defaults = Open-Sora ``VAE_Temporal_SD``)."""

    in_out_channels: int = 4
    """Channels of the spatial latent it compresses."""
    latent_embed_dim: int = 4
    """Channels of the temporal latent."""
    filters: int = 128
    """Base width; level i has ``filters * channel_multipliers[i]`` channels."""
    num_res_blocks: int = 4
    """ResBlocks per level (and in the middle)."""
    channel_multipliers: tuple[int, ...] = (1, 2, 2, 4)
    """Width multipliers per level."""
    temporal_downsample: tuple[bool, ...] = (False, True, True)
    """Stride-2-in-time conv after level i (one entry per level but the last)."""
    num_groups: int = 32
    """GroupNorm groups."""
    causal_norm: bool = False
    """False = upstream Open-Sora (GroupNorm statistics over the whole chunk; released weights need it).
    True = GroupNorm per frame (exactly causal; for VAEs trained from scratch, e.g. ``tiny()``)."""

    def __post_init__(self) -> None:
        self.channel_multipliers = tuple(int(m) for m in self.channel_multipliers)
        self.temporal_downsample = tuple(bool(d) for d in self.temporal_downsample)
        if len(self.temporal_downsample) != len(self.channel_multipliers) - 1:
            raise ValueError(
                f"temporal_downsample={self.temporal_downsample}: needs len(channel_multipliers)-1 entries"
            )
        if 2 ** sum(self.temporal_downsample) != TIME_DOWNSAMPLE:
            raise ValueError(f"temporal_downsample={self.temporal_downsample}: must downsample time by 4")
        bad = [m for m in self.channel_multipliers if (self.filters * m) % self.num_groups]
        if bad:
            raise ValueError(f"num_groups={self.num_groups} must divide filters*multiplier for {bad}")


@dataclass
class VideoVAEConfig:
    """The Open-Sora v1.2 video VAE pipeline: spatial VAE then temporal VAE, chunked, normalised."""

    spatial: VAE2DConfig = field(default_factory=VAE2DConfig)
    """Per-frame AutoencoderKL (SDXL architecture by default)."""
    temporal: TemporalVAEConfig = field(default_factory=TemporalVAEConfig)
    """Causal temporal VAE (Open-Sora's chunk-wide GroupNorm by default)."""
    micro_frame_size: int = MICRO_FRAME_SIZE
    """Pixel frames per independently encoded temporal chunk (17 -> 5 latents)."""
    shift: tuple[float, ...] = OPENSORA_SHIFT
    """Per-channel latent shift (z - shift) / scale; (0, 0, 0, 0) for a VAE trained from scratch."""
    scale: tuple[float, ...] = OPENSORA_SCALE
    """Per-channel latent scale."""

    def __post_init__(self) -> None:
        self.shift = tuple(float(s) for s in self.shift)
        self.scale = tuple(float(s) for s in self.scale)
        n = self.temporal.latent_embed_dim
        if len(self.shift) != n or len(self.scale) != n:
            raise ValueError(
                f"shift/scale need {n} entries (temporal.latent_embed_dim), got {self.shift}/{self.scale}"
            )
        if any(s <= 0 for s in self.scale):
            raise ValueError(f"scale={self.scale}: entries must be > 0")
        if self.spatial.latent_channels != self.temporal.in_out_channels:
            raise ValueError("spatial.latent_channels must equal temporal.in_out_channels")
        if self.micro_frame_size < 1 or self.micro_frame_size % TIME_DOWNSAMPLE != 1:
            raise ValueError(f"micro_frame_size={self.micro_frame_size} must be 1 + 4k (e.g. 17)")

    @classmethod
    def tiny(cls, **overrides: object) -> VideoVAEConfig:
        """CPU-sized pipeline with the same frame arithmetic and 8× spatial downsampling (causal GroupNorm)."""
        kw: dict = dict(
            spatial=VAE2DConfig.tiny(),
            temporal=TemporalVAEConfig(filters=8, num_res_blocks=1, num_groups=4, causal_norm=True),
            shift=(0.0, 0.0, 0.0, 0.0),
            scale=(1.0, 1.0, 1.0, 1.0),
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def opensora_v1_2(cls) -> VideoVAEConfig:
        """Exactly the released OpenSoraVAE_V1_2 (upstream chunk-wide GroupNorm statistics)."""
        return cls(temporal=TemporalVAEConfig(causal_norm=False))

    @property
    def latent_channels(self) -> int:
        return self.temporal.latent_embed_dim

    @property
    def spatial_downsample(self) -> int:
        return self.spatial.downsample


# ---------------------------------------------------------------------------------------- layers


class CausalConv3d(nn.Module):
    """3D conv padded only at the front in time (zeros), symmetric in space; inner conv at ``.conv``."""

    def __init__(self, cin: int, cout: int, kernel: int, stride_t: int = 1, bias: bool = True) -> None:
        super().__init__()
        k = kernel
        self.time_pad = (k - 1) + (1 - stride_t)
        self.padding = (k // 2, k // 2, k // 2, k // 2, self.time_pad, 0)  # (W, W, H, H, T_front, T_back)
        self.conv = nn.Conv3d(cin, cout, k, stride=(stride_t, 1, 1), bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, self.padding))


class GroupNorm3d(nn.GroupNorm):
    """GroupNorm on (B, C, T, H, W): per frame when ``causal`` (same parameters as upstream)."""

    def __init__(self, groups: int, channels: int, causal: bool) -> None:
        super().__init__(groups, channels)  # eps 1e-5, affine: nn.GroupNorm defaults, as upstream
        self.causal = causal

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.causal:
            return super().forward(x)
        b, c, t, h, w = x.shape
        y = x.transpose(1, 2).reshape(b * t, c, h, w)  # (B·T, C, H, W)
        y = F.group_norm(y, self.num_groups, self.weight, self.bias, self.eps)
        return y.view(b, t, c, h, w).transpose(1, 2)


class ResBlock3d(nn.Module):
    def __init__(self, cin: int, cout: int, groups: int, causal: bool) -> None:
        super().__init__()
        self.norm1 = GroupNorm3d(groups, cin, causal)
        self.conv1 = CausalConv3d(cin, cout, 3, bias=False)
        self.norm2 = GroupNorm3d(groups, cout, causal)
        self.conv2 = CausalConv3d(cout, cout, 3, bias=False)
        self.conv3 = CausalConv3d(cin, cout, 1, bias=False) if cin != cout else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return h + (self.conv3(x) if self.conv3 is not None else x)


class TemporalEncoder(nn.Module):
    def __init__(self, cfg: TemporalVAEConfig) -> None:
        super().__init__()
        g, c = cfg.num_groups, cfg.causal_norm
        self.conv_in = CausalConv3d(cfg.in_out_channels, cfg.filters, 3, bias=False)
        prev = cfg.filters
        self.block_res_blocks = nn.ModuleList()
        self.conv_blocks = nn.ModuleList()
        n = len(cfg.channel_multipliers)
        for i, m in enumerate(cfg.channel_multipliers):
            width = cfg.filters * m
            self.block_res_blocks.append(
                nn.ModuleList(
                    [ResBlock3d(prev if j == 0 else width, width, g, c) for j in range(cfg.num_res_blocks)]
                )
            )
            prev = width
            if i < n - 1:
                down = cfg.temporal_downsample[i]
                self.conv_blocks.append(CausalConv3d(prev, width, 3, stride_t=2) if down else nn.Identity())
        self.res_blocks = nn.ModuleList([ResBlock3d(prev, prev, g, c) for _ in range(cfg.num_res_blocks)])
        self.norm1 = GroupNorm3d(g, prev, c)
        self.conv2 = CausalConv3d(prev, 2 * cfg.latent_embed_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(x)
        for i, blocks in enumerate(self.block_res_blocks):
            for blk in blocks:
                x = blk(x)
            if i < len(self.conv_blocks):
                x = self.conv_blocks[i](x)
        for blk in self.res_blocks:
            x = blk(x)
        return self.conv2(F.silu(self.norm1(x)))


class TemporalDecoder(nn.Module):
    def __init__(self, cfg: TemporalVAEConfig) -> None:
        super().__init__()
        g, c = cfg.num_groups, cfg.causal_norm
        self.temporal_downsample = cfg.temporal_downsample
        prev = cfg.filters * cfg.channel_multipliers[-1]
        self.conv1 = CausalConv3d(cfg.latent_embed_dim, prev, 3)
        self.res_blocks = nn.ModuleList([ResBlock3d(prev, prev, g, c) for _ in range(cfg.num_res_blocks)])
        n = len(cfg.channel_multipliers)
        blocks: list[nn.Module] = [nn.Identity()] * n
        convs: list[nn.Module] = [nn.Identity()] * (n - 1)
        for i in reversed(range(n)):
            width = cfg.filters * cfg.channel_multipliers[i]
            blocks[i] = nn.ModuleList(
                [ResBlock3d(prev if j == 0 else width, width, g, c) for j in range(cfg.num_res_blocks)]
            )
            prev = width
            if i > 0 and cfg.temporal_downsample[i - 1]:
                convs[i - 1] = CausalConv3d(prev, prev * 2, 3)  # depth-to-space in time follows
        self.block_res_blocks = nn.ModuleList(blocks)
        self.conv_blocks = nn.ModuleList(convs)
        self.norm1 = GroupNorm3d(g, prev, c)
        self.conv_out = CausalConv3d(prev, cfg.in_out_channels, 3)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.conv1(z)
        for blk in self.res_blocks:
            x = blk(x)
        for i in reversed(range(len(self.block_res_blocks))):
            for blk in self.block_res_blocks[i]:
                x = blk(x)
            if i > 0:
                x = self.conv_blocks[i - 1](x)
                if self.temporal_downsample[i - 1]:
                    b, c2, t, h, w = x.shape  # channel index = c * 2 + ts (C outer), as upstream
                    x = (
                        x.view(b, c2 // 2, 2, t, h, w)
                        .permute(0, 1, 3, 2, 4, 5)
                        .reshape(b, c2 // 2, 2 * t, h, w)
                    )
        return self.conv_out(F.silu(self.norm1(x)))


class TemporalVAE(nn.Module):
    """Causal temporal VAE on spatial latents: (B, 4, T, h, w) -> (B, 4, ceil(T/4), h, w)."""

    def __init__(self, cfg: TemporalVAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = TemporalEncoder(cfg)
        self.quant_conv = CausalConv3d(2 * cfg.latent_embed_dim, 2 * cfg.latent_embed_dim, 1)
        self.post_quant_conv = CausalConv3d(cfg.latent_embed_dim, cfg.latent_embed_dim, 1)
        self.decoder = TemporalDecoder(cfg)

    def encode(self, x: torch.Tensor) -> DiagonalGaussian:
        """Front-pad ``(4 - T % 4) % 4`` zero frames (an image becomes 3 zero frames + image)."""
        pad = (-x.shape[2]) % TIME_DOWNSAMPLE
        x = F.pad(x, (0, 0, 0, 0, pad, 0))
        return DiagonalGaussian.from_moments(self.quant_conv(self.encoder(x)))

    def decode(self, z: torch.Tensor, num_frames: int) -> torch.Tensor:
        """Decode 4·T_z frames and drop the ``(4 - num_frames % 4) % 4`` front-padding frames."""
        x = self.decoder(self.post_quant_conv(z))
        return x[:, :, (-num_frames) % TIME_DOWNSAMPLE :]


# ---------------------------------------------------------------------------------------- pipeline


class VideoAutoencoder(nn.Module):
    """``OpenSoraVAE_V1_2``: encode = spatial then temporal; decode = temporal then spatial.

    ``encode(x)`` takes pixels (B, 3, T, H, W) in [-1, 1] and returns normalised latents
    (B, 4, latent_frames(T), H/8, W/8); ``decode(z, num_frames)`` inverts it. Both chunk time into
    ``micro_frame_size`` pixel frames (5 latents) encoded independently, as upstream.
    State-dict names: ``spatial_vae.module.*``, ``temporal_vae.*``, buffers ``shift``/``scale``.
    """

    def __init__(self, cfg: VideoVAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.spatial_vae = SpatialVAE(cfg.spatial)
        self.temporal_vae = TemporalVAE(cfg.temporal)
        self.register_buffer("shift", torch.tensor(cfg.shift).view(1, -1, 1, 1, 1))
        self.register_buffer("scale", torch.tensor(cfg.scale).view(1, -1, 1, 1, 1))

    @property
    def micro_z_frame_size(self) -> int:
        return latent_frames(self.cfg.micro_frame_size, self.cfg.micro_frame_size)

    def latent_frames(self, num_frames: int) -> int:
        return latent_frames(num_frames, self.cfg.micro_frame_size)

    def latent_shape(self, num_frames: int, height: int, width: int) -> tuple[int, int, int, int]:
        """(C, T_lat, h, w) of a clip: spatial size floors like the stride-2 convs."""
        d = self.cfg.spatial_downsample
        return (self.cfg.latent_channels, self.latent_frames(num_frames), height // d, width // d)

    def encode(
        self, x: torch.Tensor, generator: torch.Generator | None = None, sample: bool = True
    ) -> torch.Tensor:
        """Pixels (B, 3, T, H, W) in [-1, 1] -> normalised latents. Stochastic unless ``sample=False``."""
        if x.ndim != 5:
            raise ValueError(f"expected pixels (B, 3, T, H, W), got shape {tuple(x.shape)}")
        x_z = self.spatial_vae.encode(x, generator=generator, sample=sample)  # (B, 4, T, h, w)
        return self.encode_spatial_latents(x_z, generator=generator, sample=sample)

    def encode_spatial_latents(
        self, x_z: torch.Tensor, generator: torch.Generator | None = None, sample: bool = True
    ) -> torch.Tensor:
        """Scaled spatial latents (B, 4, T, h, w) -> normalised latents: the temporal half of :meth:`encode`."""
        zs = []
        for i in range(0, x_z.shape[2], self.cfg.micro_frame_size):
            post = self.temporal_vae.encode(x_z[:, :, i : i + self.cfg.micro_frame_size])
            zs.append(post.sample(generator) if sample else post.mode())
        z = torch.cat(zs, dim=2)
        return (z - self.shift) / self.scale

    def decode(self, z: torch.Tensor, num_frames: int, frames: Sequence[int] | None = None) -> torch.Tensor:
        """Normalised latents (B, 4, T_lat, h, w) -> pixels (B, 3, num_frames, H, W); with ``frames``
        only those pixel frames (B, 3, len(frames), H, W): the 2D decoder runs per frame, so a caller
        that reads one frame of a plan skips the rest."""
        expected = self.latent_frames(num_frames)
        if z.shape[2] != expected:
            raise ValueError(
                f"num_frames={num_frames} needs {expected} latent frames, got {z.shape[2]}; "
                f"pass the pixel length the latents were encoded from"
            )
        z = z * self.scale + self.shift
        xs, remaining, mz = [], num_frames, self.micro_z_frame_size
        for i in range(0, z.shape[2], mz):
            n = min(self.cfg.micro_frame_size, remaining)
            xs.append(self.temporal_vae.decode(z[:, :, i : i + mz], num_frames=n))
            remaining -= self.cfg.micro_frame_size
        x = torch.cat(xs, dim=2)
        return self.spatial_vae.decode(x if frames is None else x[:, :, list(frames)])

    def forward(
        self, x: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reconstruction and its latent (for tests/metrics; VAE training lives in train/vae.py)."""
        z = self.encode(x, generator=generator)
        return self.decode(z, x.shape[2]), z
