"""Build and load GEVRM: the goal-guided policy network, the behavior planner, and the closed loop.

    model = build_policy_model(PolicyModelConfig(kind="mlp"))          # a fresh network
    model = load_policy_model("runs/policy")                           # a trained one (EMA weights)
    planner = load_planner("runs/planner", device="cuda")              # `gevrm train planner` output
    agent = load_agent("gevrm.yaml", oracle=OracleGoals)               # what `gevrm eval --policy gevrm` runs

Checkpoints are read through ``gevrm_cli.checkpoint`` (the format shared with training), so
evaluation loads a policy without importing ``train/``. Oracle goals drive the simulator's scripted
expert, so the oracle source is passed in by evaluation (``evaluation.oracle_goals.OracleGoals``);
this package knows no simulator.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, load_config, to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.models.text import TEXT_CACHE_FILE, TextEncoder
from gevrm_cli.models.vae3d import VideoAutoencoder, VideoVAEConfig
from gevrm_cli.policies.gevrm.agent import GevrmPolicy, GoalSource, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy
from gevrm_cli.policies.gevrm.networks import GoalConditionedPolicy, MLPPolicy
from gevrm_cli.utils import enable_tf32, inference_dtype, resolve_device

# the state baselines have no image encoders: state is the MLP regressor, state_diffusion the DDPM head
POLICY_CLASSES: dict[str, type[GoalConditionedPolicy]] = {
    "diffusion": DiffusionPolicy,
    "mlp": MLPPolicy,
    "state": MLPPolicy,
    "state_diffusion": DiffusionPolicy,
}
"""The network class of each ``PolicyModelConfig.kind`` (a plain mapping, no registry)."""


def build_policy_model(config: PolicyModelConfig) -> GoalConditionedPolicy:
    """A fresh network for ``config.kind``."""
    return POLICY_CLASSES[config.kind](config)


def _device(device: str | torch.device) -> torch.device:
    return resolve_device(device) if isinstance(device, str) else device


def load_policy_model(
    path: str | Path, device: str | torch.device = "cpu", ema: bool = True
) -> GoalConditionedPolicy:
    """A trained policy (eval mode; EMA weights when present) from a checkpoint or run folder."""
    device = _device(device)
    state, stored = ckpt.load_weights(path, ema=ema)
    if stored.get("kind") not in (None, "policy") or "model" not in stored:
        raise ConfigError("--checkpoint", str(path), f"is a {stored.get('kind')} checkpoint, not a policy")
    model = build_policy_model(from_dict(PolicyModelConfig, stored["model"], prefix="model."))
    model.load_state_dict(state)
    return model.to(device).eval()


def load_planner(
    path: str | Path,
    device: str | torch.device = "cpu",
    ema: bool = True,
    text_encoder: TextEncoder | None = None,
    *,
    precision: str = "fp32",
    t5_path: str | None = None,
    text_cache: str | None = None,
    text_device: str | None = None,
    text_dtype: str | None = None,
) -> Planner:
    """A trained planner (eval mode) from a `gevrm train planner` checkpoint or run folder.

    The EMA weights are used when present (Open-Sora samples from the EMA). The clips it was trained
    on are in the checkpoint's config (``planner_clips`` reads what the closed loop needs of them).
    Instructions come from ``text_cache`` (default: the run folder's ``text_cache.safetensors``) and
    each other one is encoded once; T5 (``t5_path``, else the recorded one) loads only for those.
    ``precision`` (auto | fp32 | bf16) is the autocast of ``generate``.
    """
    state, stored = ckpt.load_weights(path, ema=ema)
    if stored.get("kind") != "planner":
        raise ConfigError(
            "--planner", str(path), f"is a {stored.get('kind') or 'non-gevrm'} checkpoint, not a planner"
        )
    pcfg = from_dict(PlannerConfig, stored["planner"], prefix="planner.")
    text = pcfg.text
    recorded = text.cache_path if text.cache_path and Path(text.cache_path).is_file() else None
    text = dataclasses.replace(
        text, t5_path=t5_path or text.t5_path, cache_path=text_cache or run_text_cache(path) or recorded,
        device=text_device or text.device, dtype=text_dtype or text.dtype,  # type: ignore[arg-type]
    )  # fmt: skip
    planner = Planner(dataclasses.replace(pcfg, text=text), text_encoder=text_encoder)
    planner.load_state_dict(state)
    dev = _device(device)
    planner.inference_dtype = inference_dtype(precision, dev)
    enable_tf32(dev)
    return planner.to(dev).eval()


def load_video_vae(path: str | Path, device: str | torch.device = "cpu") -> VideoAutoencoder:
    """The VAE of a `gevrm train vae` checkpoint, or the (frozen) VAE inside a planner checkpoint."""
    state, stored = ckpt.load_weights(path, ema=True)
    kind = stored.get("kind")
    if kind == "vae":
        vae = VideoAutoencoder(from_dict(VideoVAEConfig, stored["model"], prefix="vae.model."))
        vae.load_state_dict(state)
    elif kind == "planner":
        vae = load_planner(path).vae
    else:
        raise ConfigError(
            "vae",
            str(path),
            f"is a {kind or 'non-gevrm'} checkpoint, not a VAE or planner",
        )
    return vae.to(device).eval()


def run_text_cache(path: str | Path) -> str | None:
    """The ``text_cache.safetensors`` that `gevrm train planner` wrote into the run of checkpoint ``path``."""
    found = ckpt.resolve_checkpoint(path).resolve()
    run = found.parent.parent if found.parent.name == "checkpoints" else found.parent
    cache = run / TEXT_CACHE_FILE
    return str(cache) if cache.is_file() else None


def planner_clips(path: str | Path) -> tuple[int | None, int]:
    """(frame size, frame interval) of the clips a planner checkpoint was trained on.

    They come from its config.json's ``clips`` (``train.clips.ClipsConfig``, which every `gevrm train
    planner` checkpoint records in full); (None, 1) for a checkpoint that records none.
    """
    clips = ckpt.read_checkpoint_config(path).get("clips") or {}
    size = clips.get("size")
    return (int(size) if size is not None else None), int(clips.get("frame_interval") or 1)


def load_agent_config(
    checkpoint: str | None, device: str = "cpu", overrides: dict[str, Any] | None = None
) -> GevrmPolicyConfig:
    """The closed-loop settings for ``checkpoint``: a YAML of :class:`GevrmPolicyConfig` fields
    (``checkpoint:``, ``planner:``, ``goals:``, ``replan_every:``…), or a policy checkpoint folder,
    which then runs with oracle goals; ``overrides`` (same fields, e.g. ``{"replan_every": 10}``) go
    over either. Relative paths in a YAML may be relative to the YAML file. `gevrm eval` takes the
    YAML form deprecated: its fields belong in an eval recipe's ``policy:`` block (the overrides)."""
    if not checkpoint:
        raise ConfigError(
            "--checkpoint", checkpoint, "the gevrm policy needs a policy checkpoint or a gevrm YAML"
        )
    path = Path(checkpoint)
    try:
        if path.suffix not in (".yaml", ".yml"):
            base = to_dict(GevrmPolicyConfig(checkpoint=str(path), goals="oracle"))
            return from_dict(GevrmPolicyConfig, {**base, **(overrides or {}), "device": device})
        cfg = load_config(GevrmPolicyConfig, path, device=device)
        if overrides:
            cfg = from_dict(GevrmPolicyConfig, {**to_dict(cfg), **overrides})
    except ConfigError as e:
        if e.field != GevrmPolicyConfig.__name__:
            raise
        # a check across fields (__post_init__): name the settings' source, not every field's value
        raise ConfigError("policy", checkpoint, e.problem) from None

    def near_yaml(p: str | None) -> str | None:
        return str(path.parent / p) if p and not Path(p).is_absolute() and not Path(p).exists() else p

    return dataclasses.replace(
        cfg, checkpoint=near_yaml(cfg.checkpoint) or "", planner=near_yaml(cfg.planner),
        t5_path=near_yaml(cfg.t5_path), text_cache=near_yaml(cfg.text_cache),
    )  # fmt: skip


def load_agent(
    checkpoint: str | None,
    device: str = "cpu",
    oracle: Callable[[GevrmPolicyConfig], GoalSource] | None = None,
    task_vector: Callable[[str], np.ndarray] | None = None,
    overrides: dict[str, Any] | None = None,
) -> GevrmPolicy:
    """The closed-loop GEVRM policy for `gevrm eval --policy gevrm --checkpoint X` (see
    :func:`load_agent_config` for X). ``oracle(config)`` makes the goal source for goals=oracle and
    ``task_vector`` the ``task`` lowdim input; evaluation passes both (they need the simulator)."""
    cfg = load_agent_config(checkpoint, str(resolve_device(device, field="device")), overrides)
    model = load_policy_model(cfg.checkpoint, device=cfg.device)
    model.inference_dtype = inference_dtype(cfg.precision, torch.device(cfg.device))
    enable_tf32(torch.device(cfg.device))
    goals: GoalSource | None = None
    if cfg.goals == "planner":
        if not cfg.planner:
            raise ConfigError(
                "planner", None, f"{checkpoint}: goals=planner needs `planner:` (a planner checkpoint)"
            )
        planner = load_planner(
            cfg.planner, device=cfg.device, precision=cfg.precision, t5_path=cfg.t5_path,
            text_cache=cfg.text_cache, text_device=cfg.text_device, text_dtype=cfg.text_dtype,
        )  # fmt: skip
        size, interval = planner_clips(cfg.planner)
        # the planner's training geometry becomes typed config: resize to its size, space its frames
        cfg = dataclasses.replace(
            cfg, planner_size=cfg.planner_size or size, plan_stride=cfg.plan_stride or interval
        )
        goals = PlannerGoals(planner, cfg)
    elif not model.uses_images and cfg.oracle_vae:  # no goal images: the VAE would change nothing
        raise ConfigError(
            "oracle_vae", cfg.oracle_vae, f"{checkpoint}: a {model.config.kind} policy sees no goals"
        )
    elif model.uses_images:
        if oracle is None:
            raise ConfigError(
                "goals", "oracle", f"{checkpoint}: oracle goals need the simulator (gevrm eval)"
            )
        goals = oracle(cfg)
    return GevrmPolicy(model, cfg, goals, task_vector=task_vector)


__all__ = [
    "POLICY_CLASSES",
    "build_policy_model",
    "load_agent",
    "load_agent_config",
    "load_planner",
    "load_policy_model",
    "load_video_vae",
    "planner_clips",
    "run_text_cache",
]
