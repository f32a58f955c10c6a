"""`gevrm train planner`: train the behavior planner's DiT with the masked rectified-flow loss.

One step (GEVRM paper §4.1; docs/opensora.md §9): VAE-encode the clip without gradients, look the
instruction up in a per-instruction text-feature cache (the frozen encoder runs once per distinct
instruction, before step 1, into ``OUT/text_cache.safetensors``), draw one training mask per clip (GEVRM ratios: quarter_head 0.75, …), and regress the
velocity on the generated frames only. Only the STDiT3 trains; the VAE comes from `gevrm train vae`
(``--vae``) and is frozen. Checkpoints hold the whole planner (VAE + DiT) plus its PlannerConfig, so
``load_planner(ckpt)`` (policies/gevrm/factory.py) rebuilds it alone.

    cfg = load_config(PlannerTrainConfig, "recipes/minicalvin/planner.yaml", data="mini.h5", vae="runs/vae")
    result = train_planner(cfg)
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.instructions import VAL_INSTRUCTIONS
from gevrm_cli.models.checkpoints_opensora import load_opensora_stdit3, load_opensora_vae
from gevrm_cli.models.masks import MaskGenerator, check_condition_latents
from gevrm_cli.models.planner import Planner, PlannerConfig, TextConfig, build_text_encoder
from gevrm_cli.models.text import TEXT_CACHE_FILE, TextEmbeddingCache
from gevrm_cli.models.vae3d import VideoVAEConfig, check_frame_count
from gevrm_cli.progress import Progress
from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.config import TrainConfig, TrainResult
from gevrm_cli.train.distributed import is_main_process
from gevrm_cli.train.trainer import train
from gevrm_cli.train.vae import collate_clips
from gevrm_cli.utils import sha256_file

log = logging.getLogger(__name__)


@dataclasses.dataclass
class PretrainedConfig:
    """Released weights to start from (GEVRM fine-tunes Open-Sora v1.2; loaded strictly)."""

    stdit_init: str | None = None
    """hpcai-tech/OpenSora-STDiT-v3 ``model.safetensors`` (file or folder) for the STDiT3."""
    vae_init: str | None = None
    """hpcai-tech/OpenSora-VAE-v1.2 ``model.safetensors`` (file or folder) for the frozen VAE."""
    stdit_allow_fresh: list[str] = dataclasses.field(default_factory=list)
    """STDiT key prefixes that may stay freshly initialised, e.g. ``y_embedder.`` for a caption
    projection of another width than T5's 4096; every other key must match in name and shape."""


@dataclasses.dataclass
class PlannerTrainConfig:
    """`gevrm train planner` recipe."""

    data: str = ""
    """gevrm HDF5 dataset (language windows give the instructions)."""
    vae: str | None = None
    """VAE checkpoint from `gevrm train vae` (architecture + weights; frozen here)."""
    init: str | None = None
    """Start from a planner checkpoint (its architecture wins over `planner`)."""
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig.tiny)
    """Planner architecture (VAE, STDiT3, flow, masks, text encoder; T5 from ``planner.text.t5_path``)."""
    model: PretrainedConfig = dataclasses.field(default_factory=PretrainedConfig)
    """Released Open-Sora weights to start the STDiT3 / VAE from."""
    clips: ClipsConfig = dataclasses.field(default_factory=ClipsConfig)
    """Which clips to train on (source=lang: each clip carries its instruction)."""
    train: TrainConfig = dataclasses.field(
        default_factory=lambda: TrainConfig(
            lr=1e-4,
            eps=1e-15,
            warmup_steps=1000,
            schedule="constant",
            grad_clip=1.0,
            ema_decay=0.99,
            batch_size=6,
        )
    )
    """Optimizer, schedule, checkpoints (GEVRM: lr 1e-4, EMA 0.99, eps 1e-15, warm-up 1000, grad clip 1, batch 6)."""

    def __post_init__(self) -> None:
        t_lat = check_frame_count(self.clips.frames, "clips.frames", self.planner.vae.micro_frame_size)
        if self.clips.frames < 2:
            raise ConfigError("clips.frames", self.clips.frames, "the planner needs clips of >= 2 frames")
        if not self.init:  # with --init the checkpoint's masks train (checked in build_planner)
            check_condition_latents(self.planner.masks, t_lat)
        if self.init and self.model.stdit_init:
            raise ConfigError("model.stdit_init", self.model.stdit_init, "cannot be combined with --init")
        if self.model.vae_init and (self.init or self.vae):
            raise ConfigError(
                "model.vae_init", self.model.vae_init, "cannot be combined with --vae or --init"
            )


def mask_conditioning(pcfg: PlannerConfig, clips: ClipsConfig) -> dict[str, Any]:
    """What the training masks give the test-time conditioning (stored in the run's config)."""
    t_lat = check_frame_count(clips.frames, "clips.frames", pcfg.vae.micro_frame_size)
    gen = MaskGenerator(pcfg.masks)
    return {
        "unit": "latent frames",
        "clip_latents": t_lat,
        "condition_latents": list(pcfg.masks.condition_latents),
        "prefix_rate": {str(c): round(gen.prefix_rate(t_lat, c), 6) for c in pcfg.masks.condition_latents},
    }


class TrainablePlanner(Planner):
    """The planner with ``forward`` = the training loss, so DDP's gradient hooks see a forward call.
    Same state-dict keys as :class:`Planner`."""

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:  # type: ignore[override]
        if "latents" in batch:  # pre-encoded by `gevrm encode`
            x0 = batch["latents"].float()
        else:
            with torch.no_grad():  # (B, 3, T, H, W) in [-1, 1] -> (B, 4, T_lat, h, w), stochastic as upstream
                x0 = self.vae.encode(batch["video"].float())
        return self.training_loss(None, batch["text"], latents=x0, fps=float(batch["fps"]))

    def fsdp_units(self) -> list[torch.nn.Module]:
        """FSDP units (train.sharding=fsdp): each STDiT3 block, then the STDiT3 for its embedders and
        final layer; the frozen VAE is in none, so it stays replicated and is never gathered."""
        return [*self.stdit.spatial_blocks, *self.stdit.temporal_blocks, self.stdit]


def _planner_config(
    cfg: PlannerTrainConfig, fps: float
) -> tuple[PlannerConfig, dict[str, torch.Tensor] | None]:
    """Architecture from init / vae checkpoints over the recipe; returns (config, init weights)."""
    pcfg = cfg.planner
    state = None
    if cfg.init:
        state, stored = ckpt.load_weights(cfg.init, ema=True)
        if stored.get("kind") != "planner":
            raise ConfigError("--init", cfg.init, f"is a {stored.get('kind')} checkpoint, not a planner")
        pcfg = from_dict(PlannerConfig, stored["planner"], prefix="planner.")
        # where T5 lives and runs is this machine's (the recipe's), not the --init run's
        mine = cfg.planner.text
        text = dataclasses.replace(
            pcfg.text, t5_path=mine.t5_path or pcfg.text.t5_path, cache_path=mine.cache_path,
            device=mine.device, dtype=mine.dtype,
        )  # fmt: skip
        pcfg = dataclasses.replace(pcfg, text=text)
    elif cfg.vae:
        _, stored = ckpt.load_weights(cfg.vae, ema=False)
        if stored.get("kind") != "vae":
            raise ConfigError("--vae", cfg.vae, f"is a {stored.get('kind')} checkpoint, not a VAE")
        pcfg = dataclasses.replace(pcfg, vae=from_dict(VideoVAEConfig, stored["model"], prefix="vae.model."))
    return dataclasses.replace(pcfg, fps=fps), state


def build_planner(
    cfg: PlannerTrainConfig, fps: float, texts: Sequence[str] | None = None
) -> TrainablePlanner:
    """The planner to train; with ``texts`` (the data's instructions) their embeddings are computed
    once into the run's text cache first (:func:`prepare_text_cache`), and the planner reads them there."""
    pcfg, state = _planner_config(cfg, fps)
    mf = pcfg.vae.micro_frame_size
    check_condition_latents(pcfg.masks, check_frame_count(cfg.clips.frames, "clips.frames", mf))
    if texts is not None:
        pcfg = dataclasses.replace(pcfg, text=prepare_text_cache(pcfg.text, texts, Path(cfg.train.out)))
    planner = TrainablePlanner(pcfg, text_encoder=build_text_encoder(pcfg.text))  # cached per instruction
    planner.loaded = loaded = {"init": cfg.init, "vae": cfg.vae}
    if state is not None:
        planner.load_state_dict(state)
    elif cfg.vae:
        vae_state, _ = ckpt.load_weights(cfg.vae, ema=True)
        planner.vae.load_state_dict(vae_state)
    elif cfg.model.vae_init:
        loaded["vae_init"] = _load_released(load_opensora_vae, planner.vae, cfg.model.vae_init, [])
    else:
        log.warning("training the planner on a randomly initialised VAE (pass --vae from `gevrm train vae`)")
    if cfg.model.stdit_init:
        allow = cfg.model.stdit_allow_fresh
        loaded["stdit_init"] = _load_released(
            load_opensora_stdit3, planner.stdit, cfg.model.stdit_init, allow
        )
    elif state is None:
        log.info("STDiT3 from scratch (set model.stdit_init to fine-tune the released OpenSora-STDiT-v3)")
    if pcfg.text.kind == "t5":
        loaded["t5"] = str(Path(pcfg.text.t5_path or "").resolve())
        log.info("text encoder: T5 from %s", loaded["t5"])
    planner.vae.requires_grad_(False).eval()
    return planner


def prepare_text_cache(
    text: TextConfig, texts: Sequence[str], out: Path, wait_s: float = 3600.0
) -> TextConfig:
    """Compute the embeddings of ``texts`` and of CALVIN's validation instructions once, into
    ``out/text_cache.safetensors``; return ``text`` reading that file.

    Rank 0 encodes only what no cache holds yet (``text.cache_path``, then the run's own file, so a
    --resume encodes nothing and T5 is never loaded); the other ranks wait for the file instead of
    running T5 themselves. Evaluation finds the file in the run folder (``factory.run_text_cache``).
    """
    want = list(dict.fromkeys([*texts, *VAL_INSTRUCTIONS.values()]))
    path = out / TEXT_CACHE_FILE
    if is_main_process():
        cache = TextEmbeddingCache()
        for src in (text.cache_path, path):
            if src and Path(src).is_file():
                cache.entries.update(TextEmbeddingCache.load(src).entries)
        missing = [t for t in want if t not in cache]
        t0 = time.perf_counter()
        if missing:  # only then is the encoder built (T5 loaded)
            with torch.random.fork_rng(devices=[]):  # loading T5 must not move the model init's seed
                cache.add(build_text_encoder(dataclasses.replace(text, cache_path=None)).fallback, missing)
        if missing or not path.is_file():
            cache.save(path)
            log.info("text cache %s: %d encoded in %.1fs", path, len(missing), time.perf_counter() - t0)
    else:
        deadline = time.monotonic() + wait_s
        while not (path.is_file() and all(t in TextEmbeddingCache.load(path) for t in want)):
            if time.monotonic() > deadline:
                raise GevrmError(f"{path}: rank 0 did not write the text cache within {wait_s:.0f}s")
            time.sleep(2.0)
    return dataclasses.replace(text, cache_path=str(path.resolve()))


def _load_released(loader: Any, module: torch.nn.Module, path: str, allow: list[str]) -> dict[str, Any]:
    """Strict load of released weights (only ``allow`` prefixes may stay fresh); what was loaded."""
    file = Path(path) / "model.safetensors" if Path(path).is_dir() else Path(path)
    report = loader(module, path, allow_partial=tuple(allow))
    rec = {
        "path": str(file.resolve()),
        "sha256": sha256_file(file) if file.is_file() else None,
        "tensors": report.loaded,
        "fresh": report.fresh,
        "ignored": report.ignored,
    }
    log.info(
        "loaded %s: %d tensors (sha256 %s), %d left fresh %s",
        rec["path"], report.loaded, (rec["sha256"] or "?")[:16], len(report.fresh), _short(report.fresh),
    )  # fmt: skip
    return rec


def _short(keys: list[str]) -> str:
    return "(" + ", ".join(keys[:4]) + (", …" if len(keys) > 4 else "") + ")" if keys else ""


def _loss(model: torch.nn.Module, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
    loss, info = model(batch)
    return loss, {k: v for k, v in info.items() if k != "loss"}


def _released_latents_vae(
    cfg: PlannerTrainConfig, attrs: dict[str, Any], clips: ClipsConfig
) -> PlannerTrainConfig:
    """Latents from the released Open-Sora VAE: that VAE becomes ``model.vae_init`` (unless --init)."""
    from gevrm_cli.train.encode import released_vae_file

    given = cfg.model.vae_init
    file = released_vae_file(given) if given else None
    if cfg.vae or (given and (file is None or sha256_file(file) != attrs["vae_sha256"])):
        raise ConfigError(
            "--vae" if cfg.vae else "model.vae_init", cfg.vae or given,
            f"differs from the released VAE that encoded {cfg.data} ({attrs['vae']})",
        )  # fmt: skip
    model = cfg.model if cfg.init else dataclasses.replace(cfg.model, vae_init=given or attrs["vae"])
    return dataclasses.replace(cfg, model=model, clips=clips)


def train_planner(cfg: PlannerTrainConfig, progress: Progress | None = None) -> TrainResult:
    """Train the planner DiT on ``cfg.data``; checkpoints (whole planner) under ``cfg.train.out``."""
    from gevrm_cli.train.encode import OPENSORA_VAE, LatentClips, collate_latents, is_latents_file

    data: torch.utils.data.Dataset
    if is_latents_file(cfg.data):
        data = LatentClips(cfg.data)
        fps = float(data.attrs["fps"])
        if data.attrs.get("vae_kind") == OPENSORA_VAE:
            cfg = _released_latents_vae(cfg, data.attrs, data.clips)
        else:
            if cfg.vae and ckpt.model_sha256(cfg.vae) != data.attrs["vae_sha256"]:
                raise ConfigError(
                    "--vae", cfg.vae, f"differs from the VAE that encoded {cfg.data} ({data.attrs['vae']})"
                )
            # The clip settings (and, without --vae, the VAE) are those the latents were made with.
            cfg = dataclasses.replace(cfg, vae=cfg.vae or data.attrs["vae"], clips=data.clips)
        base_collate = collate_latents
    else:
        with open_dataset(cfg.data) as ds:
            fps = float(ds.fps) / cfg.clips.frame_interval
        data = VideoClips(cfg.data, cfg.clips)
        base_collate = collate_clips
    torch.manual_seed(cfg.train.seed)  # model init is part of the run's seed
    planner = build_planner(cfg, fps, texts=data.texts)

    def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
        return {**base_collate(items), "fps": torch.tensor(fps)}

    stage = {
        "kind": "planner",
        "planner": to_dict(planner.cfg),
        "clips": to_dict(cfg.clips),
        "mask_conditioning": mask_conditioning(planner.cfg, cfg.clips),
        "data": cfg.data,
        "vae": cfg.vae,
        "init": cfg.init,
        "pretrained": planner.loaded,
    }
    return train(planner, _loss, data, cfg.train, config=stage, collate_fn=collate, progress=progress)
