"""`gevrm train policy`: train the goal-guided policy (state alignment + diffusion or MLP head).

Each sample is (current static frame x_t, goal frame x_goal, action chunk a_{t:t+H}) with the goal
relabelled from the same episode (docs/bridge_policy.md §1.4: a future frame uniformly in
[min_offset, max_offset] rows ahead, or a fixed offset; clipped to the episode end). Training applies
the bridge augmentations (random resized crop, brightness, contrast, saturation, hue) with the
*same* parameters on x_t and x_goal. Objective J = J_φ + λ J_ψ (GEVRM paper, Eq. 5); Adam lr 3e-4,
2000 warm-up steps, cosine decay, EMA 0.998 for sampling (jaxrl_m gc_ddpm_bc), all through the
common trainer (checkpoints, resume, torchrun DDP).

    cfg = load_config(PolicyTrainConfig, "recipes/minicalvin/policy.yaml", data="mini.h5")
    result = train_policy(cfg)
    model = load_policy_model(result.checkpoint)   # gevrm_cli.policies.gevrm.factory
"""

# size: the policy stage in one place: its recipe, its samples (goals, lowdim inputs) and the loss read each other's fields

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.data import schema as S
from gevrm_cli.data.loader import GoalSpec, WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.instructions import TASK_INPUTS, task_one_hot
from gevrm_cli.models.resnet import load_torchvision_file
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.policies.gevrm.networks import (
    GoalConditionedPolicy,
    block_offsets,
    lowdim_vector,
    robot_delta,
    robot_features,
    scene_features,
)
from gevrm_cli.progress import Progress
from gevrm_cli.train.augment import AugmentConfig, augment_pair, augment_views, lowdim_noise_scale
from gevrm_cli.train.config import TrainConfig, TrainResult
from gevrm_cli.train.goal_plan import GoalPlanConfig, generate_plan_goals
from gevrm_cli.train.goal_recon import GoalReconConfig, goal_rows, reconstruct_goals
from gevrm_cli.train.policy_val import action_error, heldout_batch
from gevrm_cli.train.trainer import train

log = logging.getLogger(__name__)


@dataclasses.dataclass
class PolicyDataConfig:
    """Which samples to train on."""

    camera: str = "rgb_static"
    """Camera the policy sees (GEVRM: the static camera only)."""
    wrist_camera: str = "rgb_gripper"
    """The wrist camera a policy with ``model.wrist_camera`` also reads (its current frame only)."""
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
    goal_recon: GoalReconConfig = dataclasses.field(default_factory=GoalReconConfig)
    """Replace a fraction of the goals by the planner VAE's reconstruction (train/goal_recon.py):
    what planner goals look like in the closed loop. Needs goal.mode=last."""
    goal_plan: GoalPlanConfig = dataclasses.field(default_factory=GoalPlanConfig)
    """Replace a fraction of the goals by the plan the planner makes at that frame in the closed
    loop (train/goal_plan.py): the goals GEVRM's policy tracks. Needs lang_only."""


@dataclasses.dataclass
class PolicyTrainConfig:
    """`gevrm train policy` recipe."""

    data: str = ""
    """gevrm HDF5 dataset."""
    val_data: str | None = None
    """Held-out gevrm HDF5 dataset: its first-action error is logged at every checkpoint
    (``val_*`` rows of metrics.jsonl; train/policy_val.py)."""
    val_samples: int = 512
    """Held-out samples scored at each checkpoint (evenly spread over the file)."""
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
        wrist_size: int = 0,
    ) -> None:
        cameras = (cfg.camera,) if images else ()  # the state baseline decodes no frames
        sizes = {cfg.camera: (image_size, image_size)}
        if wrist_size:
            if cfg.wrist_camera == cfg.camera:
                raise ConfigError("dataset.wrist_camera", cfg.wrist_camera, "is the policy's main camera")
            cameras += (cfg.wrist_camera,)
            sizes[cfg.wrist_camera] = (wrist_size, wrist_size)
        self.windows = WindowDataset(
            path,
            window=1,
            cameras=cameras,
            keys=(),
            goal=cfg.goal,
            goal_cameras=cameras[:1],
            resize=sizes,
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
                for src in LOWDIM_SOURCE.get(key, ()):
                    if src not in f.keys:
                        raise DatasetFormatError(
                            path, f"lowdim input {key} needs per-frame {src!r} (has: {', '.join(f.keys)})"
                        )
        for key in sorted(TASK_INPUTS):
            if key in lowdim and not cfg.lang_only:
                raise ConfigError("model.lowdim", key, f"the {key} input needs dataset.lang_only=true")
        self.path, self.cfg, self.horizon, self.resample_goals = Path(path), cfg, horizon, resample_goals
        self.lowdim, self.images, self.wrist = list(lowdim), images, bool(wrist_size)
        self._actions: np.ndarray | None = None
        self._low: dict[str, np.ndarray] | None = None
        self._recon: np.ndarray | None = None  # (N, 3, S, S) uint8 reconstructed goals
        self._recon_of: dict[int, int] = {}  # goal row -> index into _recon
        self._recon_prob = 0.0
        self._plans: np.ndarray | None = None  # (N, 3, S, S) uint8 planned goals
        self._plan_of: dict[tuple[int, int], int] = {}  # (language window, replan index) -> row of _plans
        self._plan_prob, self._replan_every = 0.0, 1

    def use_planned_goals(
        self, points: np.ndarray, frames: np.ndarray, prob: float, replan_every: int
    ) -> None:
        """Show ``frames[i]`` (plan ``points[i]`` = (language window, k)) instead of the goal of the
        samples from step k * replan_every of that window on, with probability ``prob`` per sample."""
        self._plans, self._plan_prob, self._replan_every = frames, float(prob), int(replan_every)
        self._plan_of = {(int(li), int(k)): i for i, (li, k) in enumerate(points)}

    def use_reconstructed_goals(self, rows: np.ndarray, frames: np.ndarray, prob: float) -> None:
        """Show ``frames[i]`` instead of goal row ``rows[i]`` with probability ``prob`` per sample."""
        self._recon, self._recon_prob = frames, float(prob)
        self._recon_of = {int(r): k for k, r in enumerate(rows)}

    def __len__(self) -> int:
        return len(self.windows)

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_actions"] = None  # re-read per worker
        d["_low"] = None
        return d

    def _lowdim_arrays(self) -> dict[str, np.ndarray]:
        if self._low is None:
            keys = {src for k in self.lowdim for src in LOWDIM_SOURCE.get(k, ())}
            with GevrmFile(self.path) as f:
                self._low = {k: np.asarray(f.read(k), dtype=np.float32) for k in keys}
        return self._low

    def lowdim_vector(self, row: int, ep: int, task: str, window_start: int | None = None) -> np.ndarray:
        """The lowdim input of frame ``row`` (order of ``self.lowdim``; modeling.lowdim_vector).

        robot_delta is zero on the first frame of the episode and of the language window
        (``window_start``), as in the closed loop, whose policy is reset at every subtask."""
        low = self._lowdim_arrays()
        first = row <= int(self.windows.ep_start[ep]) or (window_start is not None and row <= window_start)
        robot = low["robot_obs"][row] if "robot_obs" in low else None
        return lowdim_vector(
            self.lowdim,
            robot,
            None if first or robot is None else low["robot_obs"][row - 1],
            low["scene_obs"][row] if "scene_obs" in low else None,
            task_one_hot(task) if TASK_INPUTS & set(self.lowdim) else None,
        )

    def _starts(self, n: int) -> np.ndarray:
        """Frames where robot_delta is zero: episode starts and language window starts."""
        starts = np.zeros(n, bool)
        starts[self.windows.ep_start] = True
        starts[np.asarray(self.windows.lang_start, dtype=np.int64)] = True
        return starts

    def lowdim_stats(self) -> tuple[list[float], list[float]]:
        """Mean/std of the lowdim vector over every frame (the task one-hot is left unscaled)."""
        low = self._lowdim_arrays()
        means, stds = [], []
        for key in self.lowdim:
            if key == "task":
                means += [0.0] * 34
                stds += [1.0] * 34
                continue
            if key == "target_offset":  # per-window task: a fixed scale, 5 cm = 1, the flag as is
                means += [0.0] * 4
                stds += [TARGET_OFFSET_SCALE] * 3 + [1.0]
                continue
            if key == "robot_delta":
                x = robot_delta(low["robot_obs"], np.roll(low["robot_obs"], 1, axis=0))
                x[self._starts(len(x))] = 0.0
            elif key == "robot_obs":
                x = robot_features(low["robot_obs"])
            elif key == "block_offsets":
                x = block_offsets(low["robot_obs"], low["scene_obs"])
            else:
                x = scene_features(low["scene_obs"])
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
        goal = w[f"goal.{cam}"] if self.images else none  # uint8 (3, S, S)
        k = self._recon_of.get(row + int(w["goal_offset"]))
        # torch's generator (seeded and restored by the trainer) decides, so resume is exact
        if self._recon is not None and k is not None and float(torch.rand(())) < self._recon_prob:
            goal = torch.from_numpy(self._recon[k])
        if self._plans is not None and float(torch.rand(())) < self._plan_prob:
            li = int(self.windows.row_lang[i])
            p = self._plan_of.get((li, (row - int(self.windows.lang_start[li])) // self._replan_every))
            if p is not None:
                goal = torch.from_numpy(self._plans[p])
        out = {
            "obs": w[cam][0] if self.images else none,  # uint8 (3, S, S)
            "goal": goal,
            "actions": torch.from_numpy(self._all_actions()[idx]),  # (H, A)
            "episode": ep,
            "row": row,
            "goal_offset": int(w["goal_offset"]),
        }
        if self.wrist:
            out["wrist"] = w[self.cfg.wrist_camera][0]  # uint8 (3, w, w)
        if self.lowdim:
            li = int(self.windows.row_lang[i])
            start = int(self.windows.lang_start[li]) if li >= 0 else None
            out["lowdim"] = torch.from_numpy(self.lowdim_vector(row, ep, str(w.get("task", "")), start))
        return out


TARGET_OFFSET_SCALE = 0.05
"""Metres per unit of the target_offset input (its stats would need each frame's task)."""

LOWDIM_SOURCE = {
    "robot_obs": ("robot_obs",),
    "robot_delta": ("robot_obs",),
    "scene_obs": ("scene_obs",),
    "block_offsets": ("robot_obs", "scene_obs"),
    "target_offset": ("robot_obs", "scene_obs"),
}
"""The per-frame dataset keys each lowdim input is computed from (task comes from the language window)."""


def make_loss(aug: AugmentConfig):
    def loss_fn(model: torch.nn.Module, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        obs = goal = None
        if batch["obs"].numel():  # the state baseline's batches carry no images
            obs = batch["obs"].float() / 255.0  # (B, 3, S, S)
            goal = batch["goal"].float() / 255.0
            if aug.enabled:
                obs, goal = augment_pair(obs, goal, aug)
        extra = {}  # the wrist frame only for a model that reads one
        if "wrist" in batch:
            wrist = batch["wrist"].float() / 255.0
            if aug.enabled:  # its own draw: the wrist view and the static one are different images
                wrist = augment_views(wrist, cfg=aug)[0]
            extra["wrist"] = wrist
        lowdim = batch.get("lowdim")
        if lowdim is not None and aug.enabled and aug.lowdim_noise > 0:
            lowdim = lowdim + aug.lowdim_noise * torch.randn_like(lowdim) * lowdim_noise_scale(
                getattr(model, "module", model).config, lowdim
            )
        # forward = J (DDP hooks run)
        loss, info = model(obs, goal, batch["actions"].float(), lowdim=lowdim, **extra)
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
        for enc in (model.encoder, model.goal_encoder, model.wrist_encoder):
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


def _dataset(
    cfg: PolicyTrainConfig, path: str, data_cfg: PolicyDataConfig, resample_goals: bool = True
) -> PolicyDataset:
    """The samples of ``path`` as the recipe's model reads them (training or held-out)."""
    return PolicyDataset(
        path,
        data_cfg,
        cfg.model.horizon,
        cfg.model.image_size,
        seed=cfg.train.seed,
        lowdim=cfg.model.lowdim,
        images=cfg.model.uses_images,
        resample_goals=resample_goals,
        wrist_size=cfg.model.wrist_size if cfg.model.wrist_camera else 0,
    )


def train_policy(cfg: PolicyTrainConfig, progress: Progress | None = None) -> TrainResult:
    """Train the goal-guided policy on ``cfg.data``; checkpoints under ``cfg.train.out``."""
    if not cfg.data:
        raise ConfigError("--data", cfg.data, "a gevrm HDF5 dataset is required")
    if cfg.val_data and cfg.val_samples < 1:
        raise ConfigError("val_samples", cfg.val_samples, "must be >= 1 with --val-data")
    recon, planned, aug = cfg.dataset.goal_recon, cfg.dataset.goal_plan, cfg.dataset.augment
    for key, value in (("goal_recon.vae", recon.vae), ("goal_plan.planner", planned.planner)):
        if value and not cfg.model.uses_images:  # a setting that would change nothing is refused
            raise ConfigError(f"dataset.{key}", value, f"model.kind={cfg.model.kind} sees no goal images")
    if recon.vae and planned.planner:
        raise ConfigError(
            "dataset.goal_plan.planner", planned.planner, "choose one of goal_recon and goal_plan, not both"
        )
    if aug.lowdim_noise > 0 and not (aug.enabled and cfg.model.lowdim):
        raise ConfigError(
            "dataset.augment.lowdim_noise",
            aug.lowdim_noise,
            "needs dataset.augment.enabled=true and model.lowdim inputs",
        )
    if not cfg.model.wrist_camera:  # wrist settings without the wrist camera would change nothing
        for key, given, conf in (("model.wrist_size", cfg.model.wrist_size, cfg.model),
                                 ("dataset.wrist_camera", cfg.dataset.wrist_camera, cfg.dataset)):  # fmt: skip
            if given != type(conf).__dataclass_fields__[key.split(".")[1]].default:
                raise ConfigError(
                    key, given, "needs model.wrist_camera=true (the policy reads no wrist camera)"
                )
    torch.manual_seed(cfg.train.seed)  # model init is part of the run's seed
    data = _dataset(cfg, cfg.data, cfg.dataset)
    if recon.vae and recon.prob > 0:
        rows, firsts = goal_rows(data.windows, recon.vae)
        frames = reconstruct_goals(
            cfg.data, cfg.dataset.camera, rows, firsts, cfg.model.image_size, recon, progress
        )
        data.use_reconstructed_goals(rows, frames, recon.prob)
    if planned.planner and planned.prob > 0:
        points, frames = generate_plan_goals(
            cfg.data, cfg.dataset.camera, data.windows, cfg.model.image_size, planned, progress
        )
        data.use_planned_goals(points, frames, planned.prob, planned.replan_every)
    with GevrmFile(cfg.data) as f:
        action_space = dict(f.attrs.get("action_space") or {})
        source_format = f.attrs.get("source_format")
    if S.GRIPPER_CONVENTION not in action_space and source_format == "calvin":
        # files ingested before conventions were recorded: CALVIN's gripper is ±1 by definition
        from gevrm_cli.data.ingest.calvin import ACTION_SPACE

        action_space[S.GRIPPER_CONVENTION] = ACTION_SPACE[S.GRIPPER_CONVENTION]
    model = build_policy(cfg, data.stats, action_space, data)
    stage = {**to_dict(dataclasses.replace(cfg, model=model.config)), "kind": "policy"}
    evaluate = None
    if cfg.val_data:
        no_aug = dataclasses.replace(cfg.dataset.augment, enabled=False)
        held = _dataset(
            cfg, cfg.val_data, dataclasses.replace(cfg.dataset, augment=no_aug), resample_goals=False
        )
        val = heldout_batch(held, cfg.val_samples)

        def evaluate(m: torch.nn.Module) -> dict[str, float]:
            return action_error(m, val)

    return train(
        model,
        make_loss(cfg.dataset.augment),
        data,
        cfg.train,
        config=stage,
        progress=progress,
        evaluate=evaluate,
    )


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
