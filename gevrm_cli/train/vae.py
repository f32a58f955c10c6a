"""`gevrm train vae`: train or fine-tune the planner's video VAE (2D spatial + causal 3D temporal).

Objective, following Open-Sora v1.2's VAE training (docs/opensora.md §2): pixel reconstruction (L1)
+ a small KL to N(0, I) on both posteriors + an optional LPIPS perceptual term (when its weights
are on disk) + an optional latent term asking the temporal VAE to reproduce the spatial latents.
GEVRM paper §5 fine-tunes the VAE on the robot data before the DiT (30k iterations on real robots).

    cfg = load_config(VAETrainConfig, "recipes/minicalvin/vae.yaml", data="mini.h5")
    result = train_vae(cfg)
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import torch
import torch.nn.functional as F

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.vae2d import DiagonalGaussian
from gevrm_cli.models.vae3d import VideoAutoencoder, VideoVAEConfig, check_frame_count
from gevrm_cli.progress import Progress
from gevrm_cli.train.clips import ClipsConfig, VideoClips, evenly_spaced
from gevrm_cli.train.config import TrainConfig, TrainResult
from gevrm_cli.train.trainer import train

log = logging.getLogger(__name__)


@dataclasses.dataclass
class VAELossConfig:
    """Weights of the VAE objective."""

    kl_weight: float = 1e-6
    """KL(posterior ‖ N(0, I)) weight, per latent element (Open-Sora VAE: 1e-6)."""
    perceptual_weight: float = 0.0
    """LPIPS weight (0 = off; needs lpips_weights)."""
    lpips_weights: str | None = None
    """Folder with the LPIPS AlexNet weights (see `gevrm metrics`)."""
    latent_weight: float = 0.0
    """MSE between spatial latents and their temporal-VAE reconstruction (Open-Sora VAE stage 1)."""
    spatial_weight: float = 0.0
    """L1 of the per-frame reconstruction that skips the temporal VAE (decode the spatial latents
    directly). Gives a from-scratch spatial VAE a direct gradient path: without it the randomly
    initialised temporal VAE sits between encoder and decoder and the decoder learns to ignore its
    latents (outputs the mean frame). Open-Sora instead starts from a pretrained 2D VAE."""
    foreground_weight: float = 0.0
    """Extra L1 weight on pixels that differ from their scene's median frame by more than
    ``foreground_threshold`` (blocks, arm, drawer: a few percent of a frame, which a small VAE
    otherwise leaves out). 0 = plain L1."""
    foreground_threshold: float = 0.1
    """Largest channel difference from the median frame (pixels in [-1, 1]) that still counts as background."""
    sample_posterior: bool = True
    """Decode posterior samples (Open-Sora) or the posterior means (a deterministic autoencoder that
    learns faster from scratch; the KL term still shapes the variances)."""


@dataclasses.dataclass
class VAETrainConfig:
    """`gevrm train vae` recipe."""

    data: str = ""
    """gevrm HDF5 dataset to train on."""
    init: str | None = None
    """Start from this checkpoint (its architecture wins over `model`)."""
    model: VideoVAEConfig = dataclasses.field(default_factory=VideoVAEConfig.tiny)
    """VAE architecture."""
    clips: ClipsConfig = dataclasses.field(default_factory=lambda: ClipsConfig(source="episodes"))
    """Which clips to train on."""
    loss: VAELossConfig = dataclasses.field(default_factory=VAELossConfig)
    """Objective weights."""
    freeze_spatial: bool = False
    """Train only the temporal VAE (keep a pretrained per-frame VAE fixed)."""
    logvar_init: float | None = None
    """Fresh models only: start both posteriors' log-variance at this value (e.g. -6, std 0.05).
    With the default init (logvar ~ 0, std 1) the posterior noise is ~5x the latent means, so a
    from-scratch decoder sees mostly noise and learns to ignore its latents; the tiny KL weight
    never pushes logvar down by itself. None keeps the diffusers init."""
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    """Optimizer, schedule, checkpoints."""

    def __post_init__(self) -> None:
        check_frame_count(self.clips.frames, "clips.frames", self.model.micro_frame_size)
        if self.loss.perceptual_weight > 0 and not self.loss.lpips_weights:
            raise ConfigError("loss.lpips_weights", None, "needed when loss.perceptual_weight > 0")


class TrainableVAE(VideoAutoencoder):
    """The VAE plus a training forward that also returns the posteriors (same state-dict keys)."""

    def forward(  # type: ignore[override]
        self, x: torch.Tensor, sample: bool = True, spatial: bool = False
    ) -> dict[str, Any]:
        b, c, t, h, w = x.shape
        frames = x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)  # (B·T, 3, H, W)
        post_s = self.spatial_vae.module.encode(frames)
        zs = (post_s.sample() if sample else post_s.mode()) * self.cfg.spatial.scaling_factor
        zs = zs.view(b, t, *zs.shape[1:]).permute(0, 2, 1, 3, 4)  # (B, 4, T, h, w)
        mf = self.cfg.micro_frame_size
        posts_t: list[DiagonalGaussian] = []
        recon_z = []
        for i in range(0, t, mf):
            chunk = zs[:, :, i : i + mf]
            post = self.temporal_vae.encode(chunk)
            posts_t.append(post)
            z_t = post.sample() if sample else post.mode()
            recon_z.append(self.temporal_vae.decode(z_t, num_frames=chunk.shape[2]))
        zs_rec = torch.cat(recon_z, dim=2)  # (B, 4, T, h, w)
        x_rec = self.spatial_vae.decode(zs_rec)  # (B, 3, T, H, W)
        kl = post_s.kl().sum() / b + sum(p.kl().sum() for p in posts_t) / b
        n_latent = post_s.mean[0].numel() * t + sum(p.mean[0].numel() for p in posts_t)
        out = {"recon": x_rec, "kl": kl / n_latent, "zs": zs, "zs_rec": zs_rec}
        if spatial:  # per-frame reconstruction without the temporal VAE
            out["recon_spatial"] = self.spatial_vae.decode(zs)
        return out


def _lpips(weights: str) -> torch.nn.Module:
    from gevrm_cli.metrics import lpips as lp

    loader = getattr(lp, "load_lpips", None)
    if loader is None:
        raise ConfigError("loss.perceptual_weight", weights, "this gevrm has no LPIPS weight loader")
    model = loader(weights)
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval()


def median_frame(clips: VideoClips, samples: int = 64, members: list[int] | None = None) -> torch.Tensor:
    """(3, H, W) per-pixel median of the frames of ``samples`` clips spread over the dataset (or over
    the clip indices ``members``)."""
    members = list(range(len(clips))) if members is None else members
    idx = evenly_spaced(len(members), min(samples, len(members)))
    frames = torch.cat([clips[members[int(i)]]["video"].float().permute(1, 0, 2, 3) for i in idx])
    return frames.median(dim=0).values  # frames: (N, 3, H, W)


@dataclasses.dataclass
class SceneMedians:
    """One median frame per scene and, per episode, the row of its scene's frame: the background the
    foreground weight measures against. One median over several scenes (CALVIN ABC's desks differ in
    colour and texture) counts much of every desk as foreground, and the weight no longer singles out
    the blocks (bench/README.md §2.13)."""

    frames: torch.Tensor
    """(S, 3, H, W), one median frame per scene that has clips."""
    episode_row: torch.Tensor
    """(E,) int64: the row of ``frames`` for each episode of the dataset."""

    def for_episodes(self, episodes: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W): each clip's scene median, from the clips' episode indices."""
        return self.frames[self.episode_row[episodes.long().cpu()]]


def scene_medians(clips: VideoClips, samples: int = 64) -> SceneMedians:
    """Per-scene :func:`median_frame`: ``samples`` clips spread over each scene's clips (a dataset of
    one scene gets exactly the frame :func:`median_frame` computes)."""
    with open_dataset(clips.path) as ds:
        scene_of_episode = [str(s) for s in ds.episode_scene]
    of_clip = [scene_of_episode[int(e)] for e in clips.episodes]
    scenes = sorted(set(of_clip))
    rows = {name: i for i, name in enumerate(scenes)}
    members = [[i for i, s in enumerate(of_clip) if s == name] for name in scenes]
    frames = [median_frame(clips, samples, m) for m in members]
    episode_row = torch.tensor([rows.get(s, 0) for s in scene_of_episode], dtype=torch.long)
    return SceneMedians(torch.stack(frames), episode_row)


def make_loss(
    cfg: VAELossConfig,
    perceptual: torch.nn.Module | None = None,
    median: torch.Tensor | SceneMedians | None = None,
):
    """loss_fn(model, batch) for the Trainer; ``median`` (a (3, H, W) frame, or per-scene frames
    looked up by the batch's ``episode``) enables the foreground weight."""

    def l1(rec: torch.Tensor, x: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
        err = (rec.float() - x.float()).abs()
        return err.mean() if w is None else (err * w).mean() / w.mean()

    def loss_fn(model: torch.nn.Module, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        x = batch["video"]
        w = None
        if median is not None and cfg.foreground_weight > 0:  # x: (B, 3, T, H, W)
            bg = median.for_episodes(batch["episode"]) if isinstance(median, SceneMedians) else median[None]
            fg = (x.float() - bg.to(x.device)[:, :, None]).abs().amax(1, keepdim=True)
            w = 1.0 + cfg.foreground_weight * (fg > cfg.foreground_threshold).float()
        out = model(x, sample=cfg.sample_posterior, spatial=cfg.spatial_weight > 0)
        rec = l1(out["recon"], x, w)
        loss = rec + cfg.kl_weight * out["kl"]
        info = {"l1": float(rec.detach()), "kl": float(out["kl"].detach())}
        if cfg.spatial_weight > 0:
            rec2d = l1(out["recon_spatial"], x, w)
            loss = loss + cfg.spatial_weight * rec2d
            info["l1_spatial"] = float(rec2d.detach())
        if cfg.latent_weight > 0:
            lat = F.mse_loss(out["zs_rec"].float(), out["zs"].detach().float())
            loss = loss + cfg.latent_weight * lat
            info["latent_mse"] = float(lat.detach())
        if perceptual is not None and cfg.perceptual_weight > 0:
            b, c, t, h, w = x.shape
            flat = lambda v: v.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)  # noqa: E731
            per = perceptual.to(x.device)(flat(out["recon"].float()), flat(x.float())).mean()
            loss = loss + cfg.perceptual_weight * per
            info["lpips"] = float(per.detach())
        return loss, info

    return loss_fn


def build_vae(cfg: VAETrainConfig) -> tuple[TrainableVAE, VideoVAEConfig]:
    """The model to train: from `init` (architecture and weights) or fresh from `model`."""
    model_cfg = cfg.model
    state = None
    if cfg.init:
        state, stored = ckpt.load_weights(cfg.init, ema=True)
        if "model" in stored:
            model_cfg = from_dict(VideoVAEConfig, stored["model"], prefix="model.")
    vae = TrainableVAE(model_cfg)
    if state is not None:
        missing, unexpected = vae.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ConfigError(
                "--init", cfg.init, f"weights do not fit: missing {missing[:3]}, unexpected {unexpected[:3]}"
            )
    elif cfg.logvar_init is not None:
        init_logvar(vae, cfg.logvar_init)
    if cfg.freeze_spatial:
        vae.spatial_vae.requires_grad_(False)
    return vae, model_cfg


@torch.no_grad()
def init_logvar(vae: VideoAutoencoder, value: float) -> None:
    """Set the log-variance half of both ``quant_conv`` biases to ``value`` (weights of that half to 0).

    The posterior is ``quant_conv(encoder(x)).chunk(2)`` = (mean, logvar), so this makes the initial
    posterior std ``exp(value / 2)`` everywhere while the means keep their random init."""
    for conv in (vae.spatial_vae.module.quant_conv, vae.temporal_vae.quant_conv.conv):
        half = conv.out_channels // 2
        conv.weight[half:].zero_()
        conv.bias[half:].fill_(value)


def train_vae(cfg: VAETrainConfig, progress: Progress | None = None) -> TrainResult:
    """Train the video VAE on clips of ``cfg.data``; checkpoints under ``cfg.train.out``."""
    torch.manual_seed(cfg.train.seed)  # model init is part of the run's seed
    vae, model_cfg = build_vae(cfg)
    clips = VideoClips(cfg.data, cfg.clips)
    perceptual = _lpips(cfg.loss.lpips_weights) if cfg.loss.perceptual_weight > 0 else None
    median = scene_medians(clips) if cfg.loss.foreground_weight > 0 else None
    stage = {**to_dict(dataclasses.replace(cfg, model=model_cfg)), "kind": "vae"}
    return train(
        vae,
        make_loss(cfg.loss, perceptual, median),
        clips,
        cfg.train,
        config=stage,
        collate_fn=collate_clips,
        progress=progress,
    )


def collate_clips(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack videos; keep strings as lists."""
    return {
        "video": torch.stack([it["video"] for it in items]),  # (B, 3, T, H, W)
        "text": [it["text"] for it in items],
        "task": [it["task"] for it in items],
        "episode": torch.tensor([it["episode"] for it in items]),
        "start": torch.tensor([it["start"] for it in items]),
    }


def load_vae(path: str, device: str | torch.device = "cpu", ema: bool = True) -> VideoAutoencoder:
    """A trained VAE (eval mode) from a `gevrm train vae` checkpoint or run folder."""
    state, stored = ckpt.load_weights(path, ema=ema)
    if stored.get("kind") not in (None, "vae"):
        raise ConfigError("--vae", path, f"is a {stored.get('kind')} checkpoint, not a VAE")
    model_cfg = from_dict(VideoVAEConfig, stored["model"], prefix="model.")
    vae = VideoAutoencoder(model_cfg)
    vae.load_state_dict(state)
    return vae.to(device).eval()
