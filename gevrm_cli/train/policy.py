"""`gevrm train policy`: train the goal-guided policy (state alignment + diffusion or MLP head).

Each sample is (current static frame x_t, goal frame x_goal, action chunk a_{t:t+H}) with the goal
relabelled from the same episode (bridge_policy.md A.4: a future frame uniformly in
[min_offset, max_offset] rows ahead, or a fixed offset; clipped to the episode end). Training applies
the bridge augmentations (random resized crop, brightness, contrast, saturation, hue) with the
*same* parameters on x_t and x_goal. Objective J = J_φ + λ J_ψ (GEVRM paper, Eq. 5); Adam lr 3e-4,
2000 warm-up steps, cosine decay, EMA 0.998 for sampling (jaxrl_m gc_ddpm_bc), all through the
common trainer (checkpoints, resume, torchrun DDP).

    cfg = load_config(PolicyTrainConfig, "recipes/minicalvin/policy.yaml", data="mini.h5")
    result = train_policy(cfg)
    model = load_policy_model(result.checkpoint)   # gevrm_cli.policies.gevrm.factory
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.data import schema as S
from gevrm_cli.data.loader import GoalSpec, WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.instructions import task_one_hot
from gevrm_cli.models.resnet import load_torchvision_file
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.policies.gevrm.modeling import GoalConditionedPolicy, robot_delta
from gevrm_cli.progress import Progress
from gevrm_cli.train.config import TrainConfig, TrainResult
from gevrm_cli.train.trainer import train

log = logging.getLogger(__name__)


@dataclasses.dataclass
class AugmentConfig:
    """Bridge training augmentations, identical for obs and goal (bridge_policy.md B.1)."""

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


@dataclasses.dataclass
class PolicyDataConfig:
    """Which samples to train on."""

    camera: str = "rgb_static"
    """Camera the policy sees (GEVRM: the static camera only)."""
    action_key: str = "rel_actions"
    """Per-frame action array (CALVIN: rel_actions; Bridge/teleop: actions)."""
    goal: GoalSpec = dataclasses.field(default_factory=GoalSpec)
    """Goal relabelling (which future frame of the same episode is the goal)."""
    lang_only: bool = False
    """Only frames inside language windows (goals then stay inside the window)."""
    scenes: list[str] | None = None
    """Keep only these scenes (CALVIN ABC→D: [A, B, C])."""
    max_episodes: int | None = None
    """Train on the first N episodes only (learning curves against the number of demonstrations)."""
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    """Training augmentations."""


@dataclasses.dataclass
class PolicyTrainConfig:
    """`gevrm train policy` recipe."""

    data: str = ""
    """gevrm HDF5 dataset."""
    init: str | None = None
    """Start from this policy checkpoint (its architecture wins over `model`)."""
    encoder_weights: str | None = None
    """Optional local torchvision resnet34 ImageNet weights for both encoders (resnet34-b627a593.pth)."""
    model: PolicyModelConfig = dataclasses.field(default_factory=PolicyModelConfig)
    """Policy architecture and action handling."""
    dataset: PolicyDataConfig = dataclasses.field(default_factory=PolicyDataConfig)
    """Samples, goal relabelling, augmentation."""
    train: TrainConfig = dataclasses.field(
        default_factory=lambda: TrainConfig(
            lr=3e-4,
            eps=1e-8,
            warmup_steps=2000,
            schedule="cosine",
            grad_clip=None,
            ema_decay=0.998,
            batch_size=256,
        )
    )
    """Optimizer and schedule (jaxrl_m gc_ddpm_bc: Adam 3e-4 eps 1e-8, warm-up 2000, cosine, no clipping, EMA 0.998)."""


# --------------------------------------------------------------------------------------------------
# Data


class PolicyDataset(torch.utils.data.Dataset):
    """(obs, goal, action chunk) samples; chunks past the episode end repeat the last action (jaxrl_m)."""

    def __init__(
        self,
        path: str | Path,
        cfg: PolicyDataConfig,
        horizon: int,
        image_size: int,
        seed: int = 0,
        resample_goals: bool = True,
        lowdim: list[str] | tuple[str, ...] = (),
        images: bool = True,
    ) -> None:
        self.windows = WindowDataset(
            path,
            window=1,
            cameras=(cfg.camera,) if images else (),  # the state baseline decodes no frames
            keys=(),
            goal=cfg.goal,
            resize=(image_size, image_size),
            lang_only=cfg.lang_only,
            scenes=tuple(cfg.scenes) if cfg.scenes else None,
            episodes=list(range(cfg.max_episodes)) if cfg.max_episodes else None,
            seed=seed,
        )
        with GevrmFile(path) as f:
            if cfg.action_key not in f.keys:
                raise DatasetFormatError(path, f"no action key {cfg.action_key!r} (has: {', '.join(f.keys)})")
            self.stats = f.stats.get(cfg.action_key, {})
            for key in lowdim:
                src = LOWDIM_SOURCE.get(key)
                if src is not None and src not in f.keys:
                    raise DatasetFormatError(
                        path, f"lowdim input {key} needs per-frame {src!r} (has: {', '.join(f.keys)})"
                    )
        if "task" in lowdim and not cfg.lang_only:
            raise ConfigError("model.lowdim", "task", "the task input needs dataset.lang_only=true")
        self.path, self.cfg, self.horizon, self.resample_goals = Path(path), cfg, horizon, resample_goals
        self.lowdim, self.images = list(lowdim), images
        self._actions: np.ndarray | None = None
        self._low: dict[str, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.windows)

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_actions"] = None  # re-read per worker
        d["_low"] = None
        return d

    def _lowdim_arrays(self) -> dict[str, np.ndarray]:
        if self._low is None:
            keys = {LOWDIM_SOURCE[k] for k in self.lowdim if k in LOWDIM_SOURCE}
            with GevrmFile(self.path) as f:
                self._low = {k: np.asarray(f.read(k), dtype=np.float32) for k in keys}
        return self._low

    def lowdim_vector(self, row: int, ep: int, task: str) -> np.ndarray:
        """The concatenated lowdim input of frame ``row`` (order of ``self.lowdim``)."""
        low = self._lowdim_arrays()
        parts = []
        for key in self.lowdim:
            if key == "robot_obs":
                parts.append(low["robot_obs"][row])
            elif key == "scene_obs":
                parts.append(low["scene_obs"][row])
            elif key == "robot_delta":
                first = row <= int(self.windows.ep_start[ep])
                prev = low["robot_obs"][row if first else row - 1]
                parts.append(robot_delta(low["robot_obs"][row], prev))
            elif key == "task":
                parts.append(task_one_hot(task))
        return np.concatenate(parts).astype(np.float32)

    def lowdim_stats(self) -> tuple[list[float], list[float]]:
        """Mean/std of the lowdim vector over every frame (the task one-hot is left unscaled)."""
        low = self._lowdim_arrays()
        means, stds = [], []
        for key in self.lowdim:
            if key == "task":
                means += [0.0] * 34
                stds += [1.0] * 34
                continue
            if key == "robot_delta":
                x = low["robot_obs"]
                starts = np.zeros(len(x), bool)
                starts[self.windows.ep_start] = True
                prev = np.where(starts[:, None], x, np.roll(x, 1, axis=0))
                x = np.stack([robot_delta(a, b) for a, b in zip(x, prev)])
            else:
                x = low[key]
            means += x.mean(0).tolist()
            stds += [float(v) if v > 1e-6 else 1.0 for v in x.std(0)]
        return means, stds

    def _all_actions(self) -> np.ndarray:
        if self._actions is None:
            with GevrmFile(self.path) as f:
                self._actions = np.asarray(f.read(self.cfg.action_key), dtype=np.float32)
        return self._actions

    def __getitem__(self, i: int) -> dict[str, Any]:
        if self.resample_goals:
            # A fresh goal offset on every visit (jaxrl_m relabels each time a trajectory is read). The
            # draw comes from torch's generator, which the trainer seeds and restores, so resume is exact.
            self.windows.set_epoch(int(torch.randint(0, 2**31 - 1, (1,))))
        w = self.windows[i]
        row, ep = int(w["row"]), int(w["episode"])
        end = int(self.windows.ep_start[ep] + self.windows.ep_len[ep])  # exclusive
        idx = np.minimum(np.arange(row, row + self.horizon), end - 1)
        cam = self.cfg.camera
        none = torch.zeros(0, dtype=torch.uint8)
        out = {
            "obs": w[cam][0] if self.images else none,  # uint8 (3, S, S)
            "goal": w[f"goal.{cam}"] if self.images else none,  # uint8 (3, S, S)
            "actions": torch.from_numpy(self._all_actions()[idx]),  # (H, A)
            "episode": ep,
            "row": row,
            "goal_offset": int(w["goal_offset"]),
        }
        if self.lowdim:
            out["lowdim"] = torch.from_numpy(self.lowdim_vector(row, ep, str(w.get("task", ""))))
        return out


LOWDIM_SOURCE = {"robot_obs": "robot_obs", "robot_delta": "robot_obs", "scene_obs": "scene_obs"}
"""The per-frame dataset key each lowdim input is computed from (task comes from the language window)."""


# --------------------------------------------------------------------------------------------------
# Augmentation (torch, batched; one parameter draw per sample shared by its obs and goal)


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
    """Bridge augmentations on float (B, 3, H, W) in [0, 1]; obs[b] and goal[b] get the same parameters.

    Order as bridge's augment_order: crop → brightness → contrast → saturation → hue, each followed by
    a clip to [0, 1]. Draws come from ``generator`` (default: torch's global generator, which the
    trainer seeds per rank and restores on resume).
    """
    b = obs.shape[0]
    dev = obs.device

    def u(lo: float, hi: float) -> torch.Tensor:
        gdev = generator.device if generator is not None else dev
        return (torch.rand(b, generator=generator, device=gdev) * (hi - lo) + lo).to(dev)

    x = torch.cat([obs, goal], dim=0)  # (2B, 3, H, W): row b and B + b share parameters
    s = u(*cfg.crop_scale)
    r = torch.exp(u(math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1])))
    h, w = torch.sqrt(s / r).clamp(max=1.0), torch.sqrt(s * r).clamp(max=1.0)
    y0, x0 = u(0, 1) * (1 - h), u(0, 1) * (1 - w)
    theta = torch.zeros(b, 2, 3, device=dev, dtype=x.dtype)
    theta[:, 0, 0], theta[:, 0, 2] = w, 2 * x0 + w - 1
    theta[:, 1, 1], theta[:, 1, 2] = h, 2 * y0 + h - 1
    theta = theta.repeat(2, 1, 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False).clamp(0, 1)

    def rep(v: torch.Tensor) -> torch.Tensor:
        return v.repeat(2).view(-1, 1, 1, 1)

    x = (x + rep(u(-cfg.brightness, cfg.brightness))).clamp(0, 1)
    mean = x.mean(dim=(2, 3), keepdim=True)
    x = ((x - mean) * rep(u(*cfg.contrast)) + mean).clamp(0, 1)
    gray = _gray(x)
    x = (gray + (x - gray) * rep(u(*cfg.saturation))).clamp(0, 1)
    x = _rotate_hue(x, u(-cfg.hue, cfg.hue).repeat(2)).clamp(0, 1)
    return x[:b], x[b:]


def make_loss(aug: AugmentConfig):
    def loss_fn(model: torch.nn.Module, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        obs = goal = None
        if batch["obs"].numel():  # the state baseline's batches carry no images
            obs = batch["obs"].float() / 255.0  # (B, 3, S, S)
            goal = batch["goal"].float() / 255.0
            if aug.enabled:
                obs, goal = augment_pair(obs, goal, aug)
        lowdim = batch.get("lowdim")
        loss, info = model(obs, goal, batch["actions"].float(), lowdim=lowdim)  # forward = J (DDP hooks run)
        return loss, {k: float(v) for k, v in info.items()}

    return loss_fn


# --------------------------------------------------------------------------------------------------
# Build, train, load


def _with_action_stats(model: PolicyModelConfig, stats: dict[str, Any], key: str) -> PolicyModelConfig:
    """action_norm=normal without explicit stats: take mean/std from the dataset (stored at ingest)."""
    if model.action_norm != "normal" or model.action_mean is not None:
        return model
    if "mean" not in stats or "std" not in stats:
        raise ConfigError(
            "model.action_norm", "normal", f"the dataset has no stats for {key!r}; set model.action_mean/std"
        )
    std = [s if s > 1e-6 else 1.0 for s in stats["std"]]  # constant dimensions stay unscaled
    return dataclasses.replace(model, action_mean=list(stats["mean"]), action_std=std)


def _with_gripper_convention(
    model: PolicyModelConfig, action_space: dict[str, Any], key: str, data: str
) -> PolicyModelConfig:
    """Binarisation values from the dataset's gripper convention (Bridge {0, 1} with 1 open is not
    CALVIN's ±1); refuse to binarise a gripper whose convention the dataset does not state."""
    if model.gripper_index is None or not model.gripper_binarize or not model.gripper_from_dataset:
        return model
    conv = (action_space.get(S.GRIPPER_CONVENTION) or {}).get(key)
    if conv is None:
        raise ConfigError(
            "model.gripper_binarize", True,
            f"{data}: its action_space states no gripper convention for {key!r}; set model.gripper_binarize=false, "
            "or model.gripper_from_dataset=false with model.gripper_open/gripper_closed/gripper_threshold",
        )  # fmt: skip
    if int(conv["index"]) != model.gripper_index:
        raise ConfigError(
            "model.gripper_index",
            model.gripper_index,
            f"{data}: the gripper of {key!r} is column {conv['index']}",
        )
    return dataclasses.replace(
        model,
        gripper_open=float(conv["open"]),
        gripper_closed=float(conv["closed"]),
        gripper_threshold=float(conv["threshold"]),
    )


def build_policy(
    cfg: PolicyTrainConfig,
    stats: dict[str, Any],
    action_space: dict[str, Any] | None = None,
    data: PolicyDataset | None = None,
) -> GoalConditionedPolicy:
    """Fresh (or `init`) model; ImageNet encoder weights when `encoder_weights` is set."""
    model_cfg = _with_action_stats(cfg.model, stats, cfg.dataset.action_key)
    if action_space is not None:
        model_cfg = _with_gripper_convention(model_cfg, action_space, cfg.dataset.action_key, cfg.data)
    if model_cfg.lowdim and model_cfg.lowdim_mean is None and data is not None:
        mean, std = data.lowdim_stats()
        model_cfg = dataclasses.replace(model_cfg, lowdim_mean=mean, lowdim_std=std)
    state = None
    if cfg.init:
        state, stored = ckpt.load_weights(cfg.init, ema=True)
        if "model" in stored:
            model_cfg = from_dict(PolicyModelConfig, stored["model"], prefix="model.")
    model = build_policy_model(model_cfg)
    if state is not None:
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ConfigError(
                "--init", cfg.init, f"weights do not fit: missing {missing[:3]}, unexpected {unexpected[:3]}"
            )
    elif cfg.encoder_weights:
        for enc in (model.encoder, model.goal_encoder):
            if enc is not None:
                report = load_torchvision_file(enc, cfg.encoder_weights)
        log.info(
            "ImageNet weights: %d loaded, %d adapted, %d BatchNorm statistics dropped (GroupNorm), %d unused",
            len(report.loaded),
            len(report.adapted),
            len(report.skipped_groupnorm),
            len(report.skipped_other),
        )
    return model


def train_policy(cfg: PolicyTrainConfig, progress: Progress | None = None) -> TrainResult:
    """Train the goal-guided policy on ``cfg.data``; checkpoints under ``cfg.train.out``."""
    if not cfg.data:
        raise ConfigError("--data", cfg.data, "a gevrm HDF5 dataset is required")
    torch.manual_seed(cfg.train.seed)  # model init is part of the run's seed
    data = PolicyDataset(
        cfg.data,
        cfg.dataset,
        cfg.model.horizon,
        cfg.model.image_size,
        seed=cfg.train.seed,
        lowdim=cfg.model.lowdim,
        images=cfg.model.kind != "state",
    )
    with GevrmFile(cfg.data) as f:
        action_space = dict(f.attrs.get("action_space") or {})
        source_format = f.attrs.get("source_format")
    if S.GRIPPER_CONVENTION not in action_space and source_format == "calvin":
        # files ingested before conventions were recorded: CALVIN's gripper is ±1 by definition
        from gevrm_cli.data.ingest.calvin import ACTION_SPACE

        action_space[S.GRIPPER_CONVENTION] = ACTION_SPACE[S.GRIPPER_CONVENTION]
    model = build_policy(cfg, data.stats, action_space, data)
    stage = {**to_dict(dataclasses.replace(cfg, model=model.config)), "kind": "policy"}
    return train(model, make_loss(cfg.dataset.augment), data, cfg.train, config=stage, progress=progress)


__all__ = [
    "AugmentConfig",
    "PolicyDataConfig",
    "PolicyDataset",
    "PolicyTrainConfig",
    "augment_pair",
    "build_policy",
    "make_loss",
    "train_policy",
]
