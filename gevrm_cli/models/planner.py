"""GEVRM's robot behavior planner: video VAE + STDiT3 + text encoder, sampled with rectified flow.

How the pieces fit (GEVRM paper §4.1, Open-Sora v1.2 = docs/opensora.md §9):

* ``vae3d.VideoAutoencoder`` (``vae2d.SpatialVAE`` per frame, 8×8, then the causal
  ``vae3d.TemporalVAE``, 4× in time, in 17-frame chunks) maps pixels (B, 3, T, H, W) in [-1, 1] to
  normalised latents (B, 4, T_lat, H/8, W/8); 51 frames -> 15 latents, 17 -> 5.
* ``text`` encoders turn instructions into (B, L, D) features + a (B, L) token mask (T5-XXL from a
  local folder, or the download-free ``HashTextEncoder``, or a ``TextEmbeddingCache``).
* ``stdit.STDiT3`` predicts the rectified-flow velocity of noisy latents given the text, the
  timestep, fps and a per-frame ``x_mask`` (False = clean conditioning frame).
* ``flow.RectifiedFlow`` gives the training loss (logit-normal t, resolution/length shift from the
  true latent length, loss only on generated frames) and the Euler sampler (text-only CFG with the
  model's learned null caption; conditioning latents re-imposed after every step).
* ``masks.MaskGenerator`` draws the training masks (GEVRM: quarter_head 0.75, …).

Training (trainer engineer, ``train/planner.py``): ``loss, info = planner.training_loss(frames,
instructions, generator)`` — VAE encode without grad, draw masks, flow loss; only ``planner.stdit``
needs an optimiser (``planner.vae`` is frozen here; VAE training is ``train/vae.py``).
Inference (closed-loop eval every L_test steps, ``gevrm generate``)::

    planner = Planner(PlannerConfig.tiny())            # or Planner(cfg, text_encoder=T5TextEncoder(path))
    frames = planner.generate(obs, ["open the drawer"], num_frames=17, steps=50, cfg_scale=7.0, generator=g)
    # obs: (B, Tc, H, W, 3) uint8 (or float in [0, 1]), Tc legal (1, 5, 9, 13, 17, …) -> (B, 17, H, W, 3) uint8

The returned clip includes the Tc condition frames (decoded from their latents, so close to but
not bit-equal to the observation), matching the generated-goals file contract.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.flow import FlowConfig, RectifiedFlow, randn_rows
from gevrm_cli.models.masks import MaskConfig, MaskGenerator
from gevrm_cli.models.stdit import STDiT3, STDiTConfig
from gevrm_cli.models.text import (
    CachedTextEncoder,
    HashTextConfig,
    HashTextEncoder,
    LazyTextEncoder,
    T5TextEncoder,
    TextEmbeddingCache,
    TextEncoder,
    t5_checkpoint_width,
)
from gevrm_cli.models.vae3d import VideoAutoencoder, VideoVAEConfig, check_frame_count
from gevrm_cli.utils import inference_autocast, resolve_device


@dataclass
class TextConfig:
    """Which text encoder feeds the planner."""

    kind: Literal["hash", "t5"] = "hash"
    """"hash": built-in, no download; "t5": T5-v1.1-XXL from ``t5_path``."""
    t5_path: str | None = None
    """Local folder of a T5 checkpoint (config.json, weights, tokenizer); required for kind="t5"
    unless every instruction is in the cache (it is loaded on the first instruction that is not)."""
    t5_dim: int = 4096
    """Width of the T5 features (its ``d_model``; T5-v1.1-XXL: 4096), checked against the checkpoint."""
    cache_path: str | None = None
    """TextEmbeddingCache (safetensors) served first; misses go to the encoder and stay cached in
    memory. `gevrm train planner` writes one into its run folder (``text_cache.safetensors``)."""
    device: str = "auto"
    """Where T5 runs: auto (this process's GPU, cuda:LOCAL_RANK, else cpu), cpu, cuda, cuda:N."""
    dtype: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    """T5's weight dtype: auto is bf16 on CUDA (as Open-Sora runs it) and fp32 on CPU."""
    hash: HashTextConfig = field(default_factory=HashTextConfig)
    """Settings of the built-in encoder."""

    def __post_init__(self) -> None:
        if self.kind not in ("hash", "t5"):
            raise ValueError(f"kind={self.kind!r} must be 'hash' or 't5'")
        if self.t5_dim < 1:
            raise ValueError(f"t5_dim={self.t5_dim} must be >= 1")

    @property
    def dim(self) -> int:
        return self.t5_dim if self.kind == "t5" else self.hash.dim

    @property
    def max_length(self) -> int:
        return 300 if self.kind == "t5" else self.hash.max_length


@dataclass
class PlannerConfig:
    """Architecture + sampling defaults of the behavior planner (stored in the checkpoint's config.json)."""

    vae: VideoVAEConfig = field(default_factory=VideoVAEConfig)
    """Video VAE (Open-Sora v1.2 sizes by default)."""
    stdit: STDiTConfig = field(default_factory=STDiTConfig)
    """Diffusion transformer (STDiT3-XL/2 by default)."""
    flow: FlowConfig = field(default_factory=FlowConfig)
    """Rectified-flow training/sampling settings."""
    masks: MaskConfig = field(default_factory=MaskConfig)
    """Training mask ratios (GEVRM appendix table)."""
    text: TextConfig = field(default_factory=lambda: TextConfig(kind="t5"))
    """Text encoder."""
    fps: float = 30.0
    """Clip frame rate fed to the fps embedder (GEVRM: 30 for CALVIN, 5 for Bridge)."""

    def __post_init__(self) -> None:
        if self.stdit.in_channels != self.vae.latent_channels:
            raise ValueError(
                f"stdit.in_channels={self.stdit.in_channels} must equal the VAE latent channels {self.vae.latent_channels}"
            )
        if self.stdit.caption_channels != self.text.dim:
            raise ValueError(
                f"stdit.caption_channels={self.stdit.caption_channels} must equal the text dim {self.text.dim}"
            )
        if self.stdit.model_max_length < self.text.max_length:
            raise ValueError(
                f"stdit.model_max_length={self.stdit.model_max_length} must be >= text max_length {self.text.max_length}"
            )
        if self.fps <= 0:
            raise ValueError(f"fps={self.fps} must be > 0")

    @classmethod
    def tiny(cls, **overrides: object) -> PlannerConfig:
        """CPU-sized planner: tiny VAE, tiny STDiT, 32-d hashed text (tests, embedded benchmark)."""
        kw: dict = dict(
            vae=VideoVAEConfig.tiny(),
            stdit=STDiTConfig.from_preset("tiny"),
            text=TextConfig(kind="hash", hash=HashTextConfig(dim=32, max_length=16)),
            # Short clips: quarter_head alone never conditions 2 latents at T < 8 (masks.py).
            masks=MaskConfig(quarter_head=0.5, condition_prefix=0.25),
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def gevrm(cls, t5_path: str | None = None) -> PlannerConfig:
        """The paper's planner: OpenSoraVAE_V1_2 + STDiT3-XL/2 (frozen y_embedder) + T5-XXL."""
        return cls(
            vae=VideoVAEConfig.opensora_v1_2(),
            stdit=STDiTConfig.from_preset("XL/2", freeze_y_embedder=True),
            text=TextConfig(kind="t5", t5_path=t5_path),
        )


_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def build_text_encoder(cfg: TextConfig, device: str | torch.device | None = None) -> CachedTextEncoder:
    """The encoder named by ``cfg`` behind an instruction cache (``cfg.cache_path`` first, then every
    instruction encoded once per process). T5 comes only from a local folder whose width is checked
    here, and is loaded on the first instruction no cache holds, on ``device`` (default ``cfg.device``)."""
    cache = TextEmbeddingCache.load(cfg.cache_path) if cfg.cache_path else TextEmbeddingCache()
    if len(cache):
        emb, _ = next(iter(cache.entries.values()))
        if tuple(emb.shape) != (cfg.max_length, cfg.dim):
            raise ConfigError(
                "text.cache_path", cfg.cache_path,
                f"holds {tuple(emb.shape)} embeddings, the planner's text is ({cfg.max_length}, {cfg.dim})",
            )  # fmt: skip
    if cfg.kind == "t5":
        enc: TextEncoder = _lazy_t5(cfg, device, cached=len(cache) > 0)
    else:
        enc = HashTextEncoder(cfg.hash)
    return CachedTextEncoder(cache, fallback=enc)


def _lazy_t5(cfg: TextConfig, device: str | torch.device | None, cached: bool) -> LazyTextEncoder:
    """T5 from ``cfg.t5_path``, checked now when the folder is here (or nothing is cached), loaded later."""
    path = cfg.t5_path
    if path is None and not cached:
        raise ConfigError("text.t5_path", path, "kind='t5' needs a local T5 checkpoint folder")
    if path is not None and (Path(path).exists() or not cached):
        _check_t5_width(path, cfg.t5_dim)

    def build() -> TextEncoder:
        if path is None:
            raise ConfigError("text.t5_path", None, "an instruction is not cached and no T5 folder is set")
        _check_t5_width(path, cfg.t5_dim)
        dev = resolve_device(cfg.device, field="text.device") if device is None else torch.device(device)
        dtype = _DTYPES.get(cfg.dtype, torch.bfloat16 if dev.type == "cuda" else torch.float32)
        return T5TextEncoder(path, max_length=cfg.max_length, device=dev, dtype=dtype)

    return LazyTextEncoder(build, cfg.dim, cfg.max_length)


def _check_t5_width(path: str, t5_dim: int) -> None:
    width = t5_checkpoint_width(path)
    if width != t5_dim:
        raise ConfigError(
            "text.t5_dim", t5_dim,
            f"{path} is a T5 of width {width} (config.json d_model): set text.t5_dim and stdit.caption_channels to {width}",
        )  # fmt: skip


def frames_to_pixels(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(B, T, H, W, 3) uint8 (0..255) or float (0..1) -> (B, 3, T, H, W) float in [-1, 1]."""
    x = torch.as_tensor(frames)
    if x.ndim != 5 or x.shape[-1] != 3:
        raise ValueError(f"expected frames (B, T, H, W, 3), got shape {tuple(x.shape)}")
    x = x.float() / 127.5 - 1.0 if x.dtype == torch.uint8 else x.float() * 2.0 - 1.0
    return x.permute(0, 4, 1, 2, 3).contiguous()


def pixels_to_frames(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, T, H, W) in [-1, 1] -> (B, T, H, W, 3) uint8 (rounded, clamped)."""
    x = ((x.float().clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
    return x.permute(0, 2, 3, 4, 1).contiguous()


@torch.no_grad()
def vae_roundtrip(vae: VideoAutoencoder, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(B, T, H, W, 3) frames → ``vae``'s encode → decode of the clip (posterior mode), uint8 on the CPU."""
    x = frames_to_pixels(frames).to(next(vae.parameters()).device)
    return pixels_to_frames(vae.decode(vae.encode(x, sample=False), x.shape[2])).cpu()


def clip_rows(last: int, first: int, frames: int, interval: int) -> np.ndarray:
    """Rows of the clip ending on ``last`` that a planner's output spans: ``frames`` rows ``interval``
    apart, the earliest clamped to ``first`` (the closed loop pads a short history with its first frame)."""
    rows = last - interval * np.arange(frames - 1, -1, -1)
    return np.maximum(rows, first)


def under_inference_autocast(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a sampling method under ``self.inference_dtype`` autocast (None: fp32, the default)."""

    @functools.wraps(fn)
    def wrapper(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
        with inference_autocast(self.device, getattr(self, "inference_dtype", None)):
            return fn(self, *args, **kwargs)

    return wrapper


class Planner(nn.Module):
    """Behavior planner P(τ_{t:T} | g, τ_{0:t}) (GEVRM paper §4.1). Submodules ``vae`` and ``stdit``.

    The text encoder is an ordinary attribute: every ``TextEncoder`` is a plain object, not an
    ``nn.Module``, so it is never in the planner's state dict, parameters or ``.to()`` (T5-XXL is
    4.7 B frozen parameters on its own device); its outputs are moved to the planner's device.
    """

    def __init__(self, cfg: PlannerConfig, text_encoder: TextEncoder | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.vae = VideoAutoencoder(cfg.vae)
        self.vae.requires_grad_(False)
        self.stdit = STDiT3(cfg.stdit)
        self.flow = RectifiedFlow(cfg.flow, spatial_downsample=cfg.vae.spatial_downsample)
        self.mask_generator = MaskGenerator(cfg.masks)
        encoder = text_encoder or build_text_encoder(cfg.text)
        if isinstance(encoder, nn.Module):  # it would join state_dict(), DDP's buffers and the optimiser
            raise TypeError(
                f"{type(encoder).__name__}: a text encoder must be a plain object, not an nn.Module"
            )
        self.text_encoder = encoder
        self.inference_dtype: torch.dtype | None = None
        """Autocast dtype of ``generate`` (``utils.inference_dtype``; ``factory.load_planner`` sets it)."""

    @property
    def device(self) -> torch.device:
        return self.stdit.x_embedder.proj.weight.device

    def encode_text(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(instructions, str):
            raise TypeError("instructions must be a list of strings, one per clip")
        y, mask = self.text_encoder.encode(list(instructions))
        return y.to(self.device, torch.float32), mask.to(self.device)

    @torch.no_grad()
    def encode_video(
        self, frames: torch.Tensor | np.ndarray, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(B, T, H, W, 3) frames -> normalised latents (B, 4, T_lat, h, w) (stochastic, as upstream)."""
        return self.vae.encode(frames_to_pixels(frames).to(self.device), generator=generator)

    @torch.no_grad()
    def reconstruct(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(B, T, H, W, 3) uint8 → the VAE's encode → decode of the same clip (posterior mode): the
        best any plan can look through this VAE, which separates its error from the planner's."""
        return vae_roundtrip(self.vae, frames)

    def _fps(self, b: int, fps: float | None) -> torch.Tensor:
        return torch.full((b,), float(fps if fps is not None else self.cfg.fps), device=self.device)

    def training_loss(
        self,
        frames: torch.Tensor | np.ndarray | None,
        instructions: Sequence[str] | None,
        generator: torch.Generator | None = None,
        latents: torch.Tensor | None = None,
        text: tuple[torch.Tensor, torch.Tensor] | None = None,
        fps: float | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Masked rectified-flow loss of one batch (paper §4.1; docs/opensora.md §9 steps 1-6).

        Pass ``frames`` (B, T, H, W, 3) or precomputed ``latents``; ``instructions`` or precomputed
        ``text=(y, y_mask)``. Returns (scalar loss, {"loss", "cond_frac"}).
        """
        x0 = latents if latents is not None else self.encode_video(frames, generator)
        x0 = x0.to(self.device)
        y, y_mask = text if text is not None else self.encode_text(instructions or [])
        b, _, t_lat, h, w = x0.shape
        x_mask = self.mask_generator.get_masks(b, t_lat, generator=generator).to(self.device)
        d = self.cfg.vae.spatial_downsample
        loss = self.flow.training_losses(
            self.stdit, x0, y.to(self.device), y_mask.to(self.device), fps=self._fps(b, fps),
            x_mask=x_mask, generator=generator, pixel_size=(h * d, w * d),
        ).mean()  # fmt: skip
        return loss, {"loss": float(loss.detach()), "cond_frac": float((~x_mask).float().mean())}

    @torch.no_grad()
    @under_inference_autocast
    def generate(
        self,
        cond_frames: torch.Tensor | np.ndarray,
        instructions: Sequence[str],
        num_frames: int,
        steps: int | None = None,
        cfg_scale: float | None = None,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        fps: float | None = None,
        on_step: Callable[[int, int], None] | None = None,
        frames: Sequence[int] | None = None,
    ) -> torch.Tensor:
        """Predict a clip of ``num_frames`` frames that starts with ``cond_frames``.

        Args:
            cond_frames: (B, Tc, H, W, 3) uint8 or float in [0, 1]; Tc must be a legal count
                (1, 5, 9, 13, 17, 18, 22, …) and smaller than ``num_frames``.
            instructions: B strings.
            num_frames: total pixel frames, legal (e.g. 17 or 51).
            steps, cfg_scale: Euler steps / text CFG (defaults: ``cfg.flow``).
            generator: on the planner's device; seeds VAE sampling and the initial noise. One per
                clip (a list) makes clip i what a one-clip call with generator i gives, up to float
                rounding of the batched networks (closed-loop planning for several envs at once).
            on_step: ``on_step(done, steps)`` after each sampler step (for a caller's progress bar).
            frames: decode only these frames of the clip (the closed loop reads one of 17 with
                goal_select=final); None: all of them.

        Returns:
            (B, num_frames or len(frames), H, W, 3) uint8 on the CPU.
        """
        x = frames_to_pixels(cond_frames).to(self.device)
        b, _, tc, H, W = x.shape
        if len(instructions) != b:
            raise ValueError(f"got {len(instructions)} instructions for {b} clips")
        k = check_frame_count(tc, "condition_frames", self.cfg.vae.micro_frame_size)
        t_lat = check_frame_count(num_frames, "num_frames", self.cfg.vae.micro_frame_size)
        if tc >= num_frames:
            raise ConfigError("num_frames", num_frames, f"must exceed the {tc} condition frames")
        c, _, h, w = self.vae.latent_shape(num_frames, H, W)
        if generator is None or isinstance(generator, torch.Generator):
            ref = self.vae.encode(x, generator=generator)  # (B, 4, k, h, w)
        else:
            if len(generator) != b:
                raise ValueError(f"got {len(generator)} generators for {b} clips")
            # clip by clip: each clip's VAE noise comes from its generator in a one-clip call's order
            ref = torch.cat([self.vae.encode(x[i : i + 1], generator=g) for i, g in enumerate(generator)])
        z = randn_rows((b, c, t_lat, h, w), generator, self.device)
        cond = torch.zeros_like(z)
        cond[:, :, :k] = ref
        cond_mask = torch.ones(b, t_lat, device=self.device)
        cond_mask[:, :k] = 0.0
        y, y_mask = self.encode_text(instructions)
        z = self.flow.sample(
            self.stdit, z, y, y_mask, fps=self._fps(b, fps), steps=steps, cfg_scale=cfg_scale,
            cond_latents=cond, cond_mask=cond_mask, generator=generator, pixel_size=(H, W), on_step=on_step,
        )  # fmt: skip
        # on CPU one clip at a time: 8 clips at once decoded 1.6x slower per clip (bench/README.md)
        if self.device.type == "cpu" and b > 1:
            return torch.cat(
                [pixels_to_frames(self.vae.decode(z[i : i + 1], num_frames, frames)) for i in range(b)]
            )
        return pixels_to_frames(self.vae.decode(z, num_frames, frames)).cpu()
