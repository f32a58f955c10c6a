"""STDiT3: Open-Sora v1.2's spatial-temporal diffusion transformer (GEVRM's planner backbone).

GEVRM paper §4.1 "Model backbone": the DiT is Open-Sora's STDiT3-XL/2 with a frozen T5 encoder,
fine-tuned with rectified flow. Architecture as docs/opensora.md §1: pairs of (spatial, temporal)
blocks; each block is adaLN-single-modulated self-attention (RMS qk-norm; RoPE on the temporal
axis only), un-gated cross-attention to the caption, and an MLP. One shared ``t_block`` turns
timestep + fps embeddings into the 6·D modulation; every block adds its own ``scale_shift_table``.
Frames with ``x_mask`` False (clean conditioning frames) are modulated as if t = 0.

Module names equal the released ``STDiT3`` state dict (``spatial_blocks.3.attn.qkv.weight``,
``y_embedder.y_embedding``, ``rope.freqs`` …), so checkpoints_opensora.py loads it directly.
Attention goes through ``torch.nn.functional.scaled_dot_product_attention``.

Caption dropout (for CFG training) is NOT drawn inside ``forward``: the caller passes ``y_drop``
(B,) bool, drawn with an explicit generator (``flow.RectifiedFlow.training_losses`` does this with
``cfg.class_dropout_prob``). Dropped samples use the learned null caption ``y_embedder.y_embedding``
with the prompt's own token mask, as upstream.

    cfg = STDiTConfig.from_preset("tiny")
    model = STDiT3(cfg)
    out = model(x, t, y, y_mask, fps=fps, x_mask=x_mask)   # (B, 2C, T, H, W) when pred_sigma
"""

# size: one network kept whole so its module names read as the released STDiT3 state dict
# (checkpoints_opensora.py maps it 1:1); the layers are small classes above the model.
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

# Presets are plain data (docs/conventions.md §4). Sizes other than "tiny"/"small" are Open-Sora's variants.
STDIT_PRESETS: dict[str, dict] = {
    "tiny": dict(depth=2, hidden_size=64, num_heads=4, caption_channels=32, model_max_length=16),
    "small": dict(depth=4, hidden_size=192, num_heads=6, caption_channels=64, model_max_length=32),
    "base": dict(depth=12, hidden_size=768, num_heads=12),
    "XL/2": dict(depth=28, hidden_size=1152, patch_size=(1, 2, 2), num_heads=16),
    "3B/2": dict(depth=28, hidden_size=1872, patch_size=(1, 2, 2), num_heads=26),
}


@dataclass
class STDiTConfig:
    """Architecture of STDiT3 (defaults = STDiT3-XL/2 as released with Open-Sora v1.2)."""

    in_channels: int = 4
    """Latent channels of the video VAE."""
    patch_size: tuple[int, int, int] = (1, 2, 2)
    """(t, h, w) patch; Open-Sora uses (1, 2, 2)."""
    hidden_size: int = 1152
    """Transformer width D."""
    depth: int = 28
    """Number of (spatial, temporal) block pairs."""
    num_heads: int = 16
    """Attention heads (head_dim = D / heads, 72 for XL/2)."""
    mlp_ratio: float = 4.0
    """MLP hidden width / D."""
    class_dropout_prob: float = 0.1
    """Probability of replacing a caption by the null caption in training (used by the flow loss)."""
    pred_sigma: bool = True
    """Keep the 2C-channel output head of the release (only the first C channels are used)."""
    caption_channels: int = 4096
    """Width of the text features (T5-XXL: 4096)."""
    model_max_length: int = 300
    """Caption tokens (T5: 300); the null caption has this many rows."""
    qk_norm: bool = True
    """RMSNorm on q and k per head."""
    input_sq_size: int = 512
    """Reference pixel side for the positional-embedding scale."""
    freeze_y_embedder: bool = False
    """requires_grad=False on the caption projection (GEVRM/Open-Sora training: True)."""
    only_train_temporal: bool = False
    """requires_grad=False on everything but the temporal blocks."""
    grad_checkpoint: bool = False
    """Recompute each block in the backward pass (Open-Sora trains XL/2 this way); no effect in eval."""

    def __post_init__(self) -> None:
        self.patch_size = tuple(int(p) for p in self.patch_size)  # type: ignore[assignment]
        if len(self.patch_size) != 3 or min(self.patch_size) < 1:
            raise ValueError(f"patch_size={self.patch_size} must be three positive ints")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"hidden_size={self.hidden_size} must be divisible by num_heads={self.num_heads}"
            )
        if (self.hidden_size // self.num_heads) % 2:
            raise ValueError(f"head_dim={self.hidden_size // self.num_heads} must be even (RoPE)")
        if self.hidden_size % 4:
            raise ValueError(f"hidden_size={self.hidden_size} must be divisible by 4 (2D sin-cos)")
        if self.depth < 1:
            raise ValueError(f"depth={self.depth} must be >= 1")
        if not 0.0 <= self.class_dropout_prob <= 1.0:
            raise ValueError(f"class_dropout_prob={self.class_dropout_prob} must be in [0, 1]")

    @property
    def out_channels(self) -> int:
        return 2 * self.in_channels if self.pred_sigma else self.in_channels

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> STDiTConfig:
        if name not in STDIT_PRESETS:
            raise ValueError(f"unknown STDiT preset {name!r}; choose one of {sorted(STDIT_PRESETS)}")
        return cls(**{**STDIT_PRESETS[name], **overrides})


# ---------------------------------------------------------------------------------------- layers


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def timestep_embedding(t: torch.Tensor, dim: int = 256, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of a raw scalar per row, ``[cos, sin]`` order (Open-Sora/DiT), in fp32."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class Mlp(nn.Module):
    """timm-style MLP (``fc1``, GELU-tanh, ``fc2``)."""

    def __init__(self, cin: int, hidden: int, cout: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cin, hidden)
        self.fc2 = nn.Linear(hidden, cout or cin)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class TimestepEmbedder(nn.Module):
    """Scalar -> D: 256-d sinusoid then Linear-SiLU-Linear (keys ``mlp.0``, ``mlp.2``)."""

    def __init__(self, hidden: int, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        return self.mlp(timestep_embedding(t, self.freq_dim).to(dtype))


class PatchEmbed3D(nn.Module):
    """Conv3d with kernel = stride = patch; zero-pads T/H/W up to multiples of the patch first."""

    def __init__(self, patch: tuple[int, int, int], cin: int, dim: int) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv3d(cin, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pt, ph, pw = self.patch
        _, _, t, h, w = x.shape
        x = F.pad(x, (0, (-w) % pw, 0, (-h) % ph, 0, (-t) % pt))
        x = self.proj(x)  # (B, D, T', H', W')
        return x.flatten(2).transpose(1, 2)  # (B, T'·H'·W', D), (t, row, col) row-major


class RMSNorm(nn.Module):
    """LlamaRMSNorm: computed in fp32, cast back, then multiplied by the weight."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = x.dtype
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * xf.to(dtype)


class RotaryEmbedding(nn.Module):
    """Interleaved (GPT-J style) RoPE as rotary_embedding_torch 0.5.3; ``freqs`` is a frozen Parameter."""

    def __init__(self, dim: int, theta: float = 10000.0) -> None:
        super().__init__()
        freqs = 1.0 / (theta ** (torch.arange(0, dim, 2)[: dim // 2].float() / dim))
        self.freqs = nn.Parameter(freqs, requires_grad=False)

    def rotate(self, x: torch.Tensor) -> torch.Tensor:
        """Rotate (..., N, head_dim) along N (positions 0..N-1)."""
        n = x.shape[-2]
        pos = torch.arange(n, device=x.device, dtype=torch.float32)
        ang = pos[:, None] * self.freqs.float()[None]  # (N, hd/2)
        ang = ang.repeat_interleave(2, dim=-1)  # [f0, f0, f1, f1, ...]
        x1, x2 = x.float().unflatten(-1, (-1, 2)).unbind(-1)
        rot = torch.stack((-x2, x1), dim=-1).flatten(-2)  # adjacent pairs (x0, x1) -> (-x1, x0)
        return (x.float() * ang.cos() + rot * ang.sin()).to(x.dtype)


class Attention(nn.Module):
    """Self-attention with fused ``qkv``, optional RMS qk-norm, optional RoPE after the norm."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = RMSNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = RMSNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: RotaryEmbedding | None = None) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)  # (B, heads, N, hd)
        if rope is not None:
            q, k = rope.rotate(q), rope.rotate(k)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class MultiHeadCrossAttention(nn.Module):
    """Queries from the video tokens, keys/values from the caption; padded caption tokens masked out."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.q_linear = nn.Linear(dim, dim)
        self.kv_linear = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q = self.q_linear(x).view(b, n, self.num_heads, self.head_dim).transpose(1, 2)
        k, v = (
            self.kv_linear(cond)
            .view(b, -1, 2, self.num_heads, self.head_dim)
            .permute(2, 0, 3, 1, 4)
            .unbind(0)
        )
        # Per-sample key mask == upstream's block-diagonal xformers mask over packed valid tokens.
        x = F.scaled_dot_product_attention(q, k, v, attn_mask=cond_mask[:, None, None, :])
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


def _select(
    x_mask: torch.Tensor | None, a: torch.Tensor, a0: torch.Tensor | None, T: int, S: int
) -> torch.Tensor:
    """Per frame: ``a`` where x_mask (frame generated) else ``a0`` (t = 0 version). (B, T·S, D)."""
    if x_mask is None or a0 is None:
        return a
    b = a.shape[0]
    a, a0 = a.expand(b, T * S, -1), a0.expand(b, T * S, -1)
    out = torch.where(x_mask[:, :, None, None], a.view(b, T, S, -1), a0.view(b, T, S, -1))
    return out.view(b, T * S, -1)


class STDiT3Block(nn.Module):
    """One spatial (attend within a frame) or temporal (attend along time per location) block."""

    def __init__(self, cfg: STDiTConfig, temporal: bool) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.temporal = temporal
        self.norm1 = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.attn = Attention(d, cfg.num_heads, cfg.qk_norm)
        self.cross_attn = MultiHeadCrossAttention(d, cfg.num_heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.mlp = Mlp(d, int(d * cfg.mlp_ratio))
        self.scale_shift_table = nn.Parameter(torch.randn(6, d) / d**0.5)

    def forward(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        y_mask: torch.Tensor,
        t_mlp: torch.Tensor,
        x_mask: torch.Tensor | None,
        t0_mlp: torch.Tensor | None,
        T: int,
        S: int,
        rope: RotaryEmbedding | None,
    ) -> torch.Tensor:
        b, _, d = x.shape
        mod = (self.scale_shift_table[None] + t_mlp.view(b, 6, d)).chunk(6, dim=1)  # each (B, 1, D)
        mod0 = (
            (self.scale_shift_table[None] + t0_mlp.view(b, 6, d)).chunk(6, dim=1)
            if t0_mlp is not None
            else None
        )
        sh_msa, sc_msa, g_msa, sh_mlp, sc_mlp, g_mlp = mod

        h = self.norm1(x)
        hm = _select(
            x_mask, modulate(h, sh_msa, sc_msa), modulate(h, mod0[0], mod0[1]) if mod0 else None, T, S
        )
        if self.temporal:
            hm = hm.view(b, T, S, d).transpose(1, 2).reshape(b * S, T, d)  # (B·S, T, D)
            hm = self.attn(hm, rope).view(b, S, T, d).transpose(1, 2).reshape(b, T * S, d)
        else:
            hm = self.attn(hm.reshape(b * T, S, d)).view(b, T * S, d)  # (B·T, S, D)
        x = x + _select(x_mask, g_msa * hm, mod0[2] * hm if mod0 else None, T, S)

        x = x + self.cross_attn(x, y, y_mask)

        h = self.norm2(x)
        hm = _select(
            x_mask, modulate(h, sh_mlp, sc_mlp), modulate(h, mod0[3], mod0[4]) if mod0 else None, T, S
        )
        hm = self.mlp(hm)
        return x + _select(x_mask, g_mlp * hm, mod0[5] * hm if mod0 else None, T, S)


class CaptionEmbedder(nn.Module):
    """Projects text features to D; holds the learned null caption ``y_embedding`` (a persistent buffer)."""

    def __init__(self, cfg: STDiTConfig) -> None:
        super().__init__()
        self.y_proj = Mlp(cfg.caption_channels, cfg.hidden_size, cfg.hidden_size)
        self.register_buffer(
            "y_embedding", torch.randn(cfg.model_max_length, cfg.caption_channels) / cfg.caption_channels**0.5
        )

    def forward(self, y: torch.Tensor, drop: torch.Tensor | None) -> torch.Tensor:
        if drop is not None:
            null = self.y_embedding[None, : y.shape[1]].to(y.dtype)
            y = torch.where(drop[:, None, None], null, y)
        return self.y_proj(y)


class PositionEmbedding2D(nn.Module):
    """Fixed 2D sin-cos: ``[sin(col ω), cos(col ω), sin(row ω), cos(row ω)]`` with Open-Sora's rescaling."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        inv_freq = 1.0 / (10000 ** (torch.arange(0, half, 2).float() / half))
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, hp: int, wp: int, scale: float, base_size: int, dtype: torch.dtype) -> torch.Tensor:
        dev = self.inv_freq.device
        row = torch.arange(hp, device=dev, dtype=torch.float32) / scale * (base_size / hp)
        col = torch.arange(wp, device=dev, dtype=torch.float32) / scale * (base_size / wp)
        rr, cc = torch.meshgrid(row, col, indexing="ij")  # (Hp, Wp)

        def sincos(v: torch.Tensor) -> torch.Tensor:
            a = v.reshape(-1)[:, None] * self.inv_freq[None]
            return torch.cat([a.sin(), a.cos()], dim=-1)

        return torch.cat([sincos(cc), sincos(rr)], dim=-1)[None].to(dtype)  # (1, S, D)


class FinalLayer(nn.Module):
    """PixArt T2IFinalLayer: LayerNorm, modulation from raw t (no SiLU), linear to patch·C_out."""

    def __init__(self, cfg: STDiTConfig) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.norm_final = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.linear = nn.Linear(d, math.prod(cfg.patch_size) * cfg.out_channels)
        self.scale_shift_table = nn.Parameter(torch.randn(2, d) / d**0.5)

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        x_mask: torch.Tensor | None,
        t0: torch.Tensor | None,
        T: int,
        S: int,
    ) -> torch.Tensor:
        h = self.norm_final(x)
        shift, scale = (self.scale_shift_table[None] + t[:, None]).chunk(2, dim=1)
        h0 = None
        if t0 is not None:
            # Deviation: upstream re-normalises the already-modulated x for the t0 branch. It only
            # changes outputs of conditioning frames, which are never used (loss-masked, re-imposed).
            shift0, scale0 = (self.scale_shift_table[None] + t0[:, None]).chunk(2, dim=1)
            h0 = modulate(h, shift0, scale0)
        return self.linear(_select(x_mask, modulate(h, shift, scale), h0, T, S))


# ---------------------------------------------------------------------------------------- model


class STDiT3(nn.Module):
    """The diffusion transformer. ``forward`` maps a noisy latent video to the velocity (and junk σ)."""

    def __init__(self, cfg: STDiTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden_size
        self.pos_embed = PositionEmbedding2D(d)
        self.rope = RotaryEmbedding(d // cfg.num_heads)
        self.x_embedder = PatchEmbed3D(cfg.patch_size, cfg.in_channels, d)
        self.t_embedder = TimestepEmbedder(d)
        self.fps_embedder = TimestepEmbedder(d)  # Open-Sora's SizeEmbedder on one scalar: same maths/keys
        self.t_block = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.y_embedder = CaptionEmbedder(cfg)
        self.spatial_blocks = nn.ModuleList([STDiT3Block(cfg, temporal=False) for _ in range(cfg.depth)])
        self.temporal_blocks = nn.ModuleList([STDiT3Block(cfg, temporal=True) for _ in range(cfg.depth)])
        self.final_layer = FinalLayer(cfg)
        self.initialize_weights()
        if cfg.freeze_y_embedder:
            self.y_embedder.y_proj.requires_grad_(False)
        if cfg.only_train_temporal:
            for name, p in self.named_parameters():
                p.requires_grad_(name.startswith("temporal_blocks."))

    def initialize_weights(self) -> None:
        """Open-Sora init (docs/opensora.md §1.8): xavier Linear, zero fps out, identity temporal blocks."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.fps_embedder.mlp[0].weight, std=0.02)
        nn.init.zeros_(self.fps_embedder.mlp[2].weight)
        nn.init.zeros_(self.fps_embedder.mlp[2].bias)
        for blk in self.temporal_blocks:
            nn.init.zeros_(blk.attn.proj.weight)
            nn.init.zeros_(blk.cross_attn.proj.weight)
            nn.init.zeros_(blk.mlp.fc2.weight)

    def null_caption(self, n: int, length: int | None = None) -> torch.Tensor:
        """The learned null caption repeated to (n, L, caption_channels)."""
        emb = self.y_embedder.y_embedding[: length or self.cfg.model_max_length]
        return emb[None].expand(n, -1, -1)

    def forward(
        self,
        x: torch.Tensor,
        timestep: torch.Tensor,
        y: torch.Tensor,
        y_mask: torch.Tensor,
        fps: torch.Tensor,
        x_mask: torch.Tensor | None = None,
        pixel_size: tuple[int, int] | None = None,
        y_drop: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Velocity prediction.

        Args:
            x: noisy latents (B, C, T, H, W).
            timestep: (B,) noise level in [0, 1000] (1000 = pure noise).
            y: caption features (B, L, caption_channels) or Open-Sora's (B, 1, L, caption_channels).
            y_mask: (B, L) 1/True = real token. Rows with no real token attend to token 0.
            fps: (B,), (1,) or (B/k,) frames per second, tiled over the batch as Open-Sora does (CFG batches).
            x_mask: (B, T) bool, True = frame being generated; False = clean conditioning frame (t=0 adaLN).
            pixel_size: (H, W) in pixels for the positional scale; default 8 × latent size.
            y_drop: (B,) bool, replace the caption by the null caption (CFG training / null branch).

        Returns:
            (B, out_channels, T, H, W) float32; channels [:C] are the velocity.
        """
        cfg = self.cfg
        dtype = self.x_embedder.proj.weight.dtype
        b, _, T, H, W = x.shape
        x = x.to(dtype)
        pt, ph, pw = cfg.patch_size
        Tp, Hp, Wp = -(-T // pt), -(-H // ph), -(-W // pw)
        S = Hp * Wp
        px_h, px_w = pixel_size if pixel_size is not None else (8 * H, 8 * W)
        scale = math.sqrt(px_h * px_w) / cfg.input_sq_size
        pos = self.pos_embed(Hp, Wp, scale, round(math.sqrt(S)), dtype)  # (1, S, D)

        timestep = (
            timestep.to(x.device).reshape(-1).expand(b) if timestep.numel() == 1 else timestep.to(x.device)
        )
        fps = torch.as_tensor(fps, device=x.device).reshape(-1)
        if fps.numel() == 0 or b % fps.numel():
            raise ValueError(f"STDiT3: fps has {fps.numel()} entries for a batch of {b} (give 1, B/k or B)")
        # Open-Sora's SizeEmbedder tiles a short fps over the batch (a CFG batch [cond, null] has 2·B rows).
        fps = fps.repeat(b // fps.numel())
        fps_emb = self.fps_embedder(fps, dtype)
        t = self.t_embedder(timestep, dtype) + fps_emb  # (B, D)
        t_mlp = self.t_block(t)  # (B, 6D)
        t0 = t0_mlp = None
        if x_mask is not None:
            x_mask = x_mask.to(x.device, torch.bool)
            if pt > 1:  # a patch spans pt frames: generated if any of its frames is
                x_mask = F.pad(x_mask, (0, Tp * pt - T), value=True).view(b, Tp, pt).any(-1)
            t0 = self.t_embedder(torch.zeros_like(timestep), dtype) + fps_emb
            t0_mlp = self.t_block(t0)

        if y.ndim == 4:  # Open-Sora layout (B, 1, L, C)
            y = y[:, 0]
        y_mask = y_mask.to(x.device, torch.bool)
        if y_mask.shape[0] != y.shape[0]:  # CFG batch: the null half reuses the prompt mask
            y_mask = y_mask.repeat(y.shape[0] // y_mask.shape[0], 1)
        empty = ~y_mask.any(dim=1, keepdim=True)
        y_mask = y_mask | (empty & (torch.arange(y_mask.shape[1], device=x.device) == 0))
        y = self.y_embedder(y.to(dtype), y_drop.to(x.device) if y_drop is not None else None)  # (B, L, D)

        h = self.x_embedder(x)  # (B, Tp·S, D)
        h = (h.view(b, Tp, S, -1) + pos[:, None]).view(b, Tp * S, -1)
        ckpt = cfg.grad_checkpoint and self.training and torch.is_grad_enabled()
        for spatial, temporal in zip(self.spatial_blocks, self.temporal_blocks):
            for blk, rope in ((spatial, None), (temporal, self.rope)):
                args = (h, y, y_mask, t_mlp, x_mask, t0_mlp, Tp, S, rope)
                h = checkpoint(blk, *args, use_reentrant=False) if ckpt else blk(*args)
        h = self.final_layer(h, t, x_mask, t0, Tp, S)  # (B, Tp·S, pt·ph·pw·C_out)

        # unpatchify: last dim read as (pt, ph, pw, C_out), C_out innermost
        c_out = cfg.out_channels
        h = h.view(b, Tp, Hp, Wp, pt, ph, pw, c_out)
        h = h.permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(b, c_out, Tp * pt, Hp * ph, Wp * pw)
        return h[:, :, :T, :H, :W].float()


def count_parameters(model: nn.Module, include_buffers: bool = False) -> int:
    """Parameters (plus persistent buffers, i.e. the checkpoint's numel, when asked)."""
    if include_buffers:
        return sum(v.numel() for v in model.state_dict().values())
    return sum(p.numel() for p in model.parameters())
