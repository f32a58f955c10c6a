"""The networks of the GEVRM goal-guided policy: encoders, state alignment, normaliser, action heads.

GEVRM paper §4.2: the current static-camera RGB image ``x`` and the goal image ``x_goal`` go through
*separate* ResNet-34 encoders ``f_ψ`` and ``f_ψ'`` (late fusion; the bridge policy instead stacks
obs and goal into one 6-channel input), are L2-normalised to ``z`` and ``ẑ`` (Eq. 1), aligned by
prototype contrastive learning (Eq. 3), and decoded into an action chunk. The training objective
is ``J = J_φ + λ J_ψ`` (Eq. 5); ``sa_lambda = 0`` is the "no SA" ablation (no prototypes built).

:class:`GoalConditionedPolicy` holds what every head shares; :class:`MLPPolicy` is the deterministic
head (the paper's Table 7 "MLP" baseline, and with ``kind="state"`` the privileged-state baseline: no
encoders, the head sees only the normalised lowdim vector); the DDPM head, GEVRM's policy, is ``modeling.py``.

Actions: CALVIN relative actions are used as they are (``action_norm="none"``, gripper ±1, the sign
taken at execution); Bridge/teleop actions are normalised by the dataset statistics
(``action_norm="normal"``), which are stored in the config and therefore travel in the checkpoint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gevrm_cli.models.alignment import StateAlignment
from gevrm_cli.models.resnet import ResNetEncoder
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig, lowdim_dim
from gevrm_cli.task_table import TASK_NAMES, TASK_SPECS
from gevrm_cli.utils import inference_autocast


def robot_delta(robot_obs: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
    """The arm's last move: first 7 dims of robot_obs[t] - robot_obs[t-1] (..., 7), Euler angles
    wrapped to ±π. ``prev=None`` (the first frame of an episode or a subtask, where a policy is
    reset) gives zeros."""
    if prev is None:
        return np.zeros(7, np.float32)
    d = np.asarray(robot_obs, dtype=np.float64)[..., :7] - np.asarray(prev, dtype=np.float64)[..., :7]
    d[..., 3:6] = (d[..., 3:6] + np.pi) % (2 * np.pi) - np.pi
    return d.astype(np.float32)


ROBOT_EULER = (slice(3, 6),)
"""Euler angles in robot_obs: the TCP orientation (CALVIN's layout: TCP position 0:3, orientation
3:6, gripper width 6, 7 joint angles, gripper action 14)."""
SCENE_EULER = (slice(9, 12), slice(15, 18), slice(21, 24))
"""Euler angles in scene_obs (the red, blue and pink blocks' orientation)."""
BLOCK_POSITIONS = (slice(6, 9), slice(12, 15), slice(18, 21))
"""Positions in scene_obs of the red, blue and pink blocks (docs/calvin.md §1.4)."""


def _sincos(x: np.ndarray, angles: tuple[slice, ...]) -> np.ndarray:
    """``x`` (..., D) with each angle slice replaced by its sine and cosine: a roll of +π and one of
    −π are one pose, and must be one input."""
    x = np.asarray(x, dtype=np.float64)
    parts, at = [], 0
    for sl in angles:
        parts += [x[..., at : sl.start], np.sin(x[..., sl]), np.cos(x[..., sl])]
        at = sl.stop
    parts.append(x[..., at:])
    return np.concatenate(parts, axis=-1).astype(np.float32)


def robot_features(robot_obs: np.ndarray) -> np.ndarray:
    """robot_obs (..., 15) → (..., 18): the TCP Euler angles as sin/cos."""
    return _sincos(robot_obs, ROBOT_EULER)


def scene_features(scene_obs: np.ndarray) -> np.ndarray:
    """scene_obs (..., 24) → (..., 33): each block's Euler angles as sin/cos."""
    return _sincos(scene_obs, SCENE_EULER)


def block_offsets(robot_obs: np.ndarray, scene_obs: np.ndarray) -> np.ndarray:
    """(..., 9): each block's position minus the TCP's (red, blue, pink): where to reach is then a
    difference the network need not learn to take between two distant input dimensions."""
    tcp = np.asarray(robot_obs, dtype=np.float64)[..., 0:3]
    scene = np.asarray(scene_obs, dtype=np.float64)
    return np.concatenate([scene[..., sl] - tcp for sl in BLOCK_POSITIONS], axis=-1).astype(np.float32)


SCENE_BLOCKS = ("block_red", "block_blue", "block_pink")
"""The blocks in `BLOCK_POSITIONS` order, as `task_table.TASK_SPECS` names a task's object."""


def target_offset(robot_obs: np.ndarray, scene_obs: np.ndarray, task: np.ndarray) -> np.ndarray:
    """(4,): the position of the block the task acts on minus the TCP's, and 1; zeros when its task
    spec names no single block (drawer, slider, lights, stack/unstack, place, push_into_drawer).
    ``task`` is the one-hot of `task_table.TASK_NAMES`: from the language window in training, from
    the instruction in the closed loop. The policy then need not learn to pick one block's coordinates
    by the task."""
    one_hot = np.asarray(task, dtype=np.float32)
    spec = TASK_SPECS[TASK_NAMES[int(one_hot.argmax())]] if one_hot.any() else []
    block = spec[1] if len(spec) > 1 and isinstance(spec[1], str) else None
    if block not in SCENE_BLOCKS:
        return np.zeros(4, np.float32)
    sl = BLOCK_POSITIONS[SCENE_BLOCKS.index(block)]
    d = np.asarray(scene_obs, dtype=np.float64)[sl] - np.asarray(robot_obs, dtype=np.float64)[0:3]
    return np.concatenate([d, [1.0]]).astype(np.float32)


def lowdim_vector(
    keys: Sequence[str],
    robot_obs: np.ndarray | None,
    prev_robot: np.ndarray | None = None,
    scene_obs: np.ndarray | None = None,
    task: np.ndarray | None = None,
) -> np.ndarray:
    """The policy's lowdim input, in ``keys`` order: the one builder for training
    (``train.policy.PolicyDataset``) and the closed loop (``agent.GevrmPolicy``), so both see the same
    vector. ``prev_robot`` is the previous frame's robot_obs in the same subtask (None at its start)."""
    parts = []
    for key in keys:
        if key == "robot_obs":
            parts.append(robot_features(robot_obs))  # type: ignore[arg-type]
        elif key == "robot_delta":
            parts.append(robot_delta(robot_obs, prev_robot))  # type: ignore[arg-type]
        elif key == "scene_obs":
            parts.append(scene_features(scene_obs))  # type: ignore[arg-type]
        elif key == "block_offsets":
            parts.append(block_offsets(robot_obs, scene_obs))  # type: ignore[arg-type]
        elif key == "target_offset":
            parts.append(target_offset(robot_obs, scene_obs, task))  # type: ignore[arg-type]
        elif key == "task":
            parts.append(np.asarray(task, dtype=np.float32))
        else:
            raise ValueError(f"unknown lowdim input {key!r}")
    return np.concatenate(parts).astype(np.float32)


class ActionNormalizer(nn.Module):
    """(a − mean) / std and back, with the stats as buffers (they also live in the config)."""

    def __init__(self, cfg: PolicyModelConfig) -> None:
        super().__init__()
        self.enabled = cfg.action_norm == "normal"
        if self.enabled and cfg.action_mean is None:
            raise ValueError(
                "action_norm=normal needs action_mean/action_std (training takes them from the dataset stats)"
            )
        mean = torch.tensor(cfg.action_mean if self.enabled else [0.0] * cfg.action_dim, dtype=torch.float32)
        std = torch.tensor(cfg.action_std if self.enabled else [1.0] * cfg.action_dim, dtype=torch.float32)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.mean) / self.std if self.enabled else a

    def unnormalize(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.std + self.mean if self.enabled else a


def preprocess_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1] → float (B, 3, size, size) in [0, 1]."""
    if images.dtype == torch.uint8:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected uint8 images (B, H, W, 3), got {tuple(images.shape)}")
        images = images.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
    if images.shape[-2:] != (size, size):
        images = F.interpolate(
            images, size=(size, size), mode="bilinear", align_corners=False, antialias=True
        )
    return images


class MLPResNet(nn.Module):
    """jaxrl_m MLPResNet: Dense(hidden) → blocks [dropout, LN, Dense(4h), swish, Dense(h), +res] → swish → Dense."""

    def __init__(self, in_dim: int, out_dim: int, cfg: ScoreNetConfig) -> None:
        super().__init__()
        h = cfg.hidden_dim
        self.inp = nn.Linear(in_dim, h)
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.Dropout(cfg.dropout),
                nn.LayerNorm(h) if cfg.use_layer_norm else nn.Identity(),
                nn.Linear(h, 4 * h),
                nn.SiLU(),
                nn.Linear(4 * h, h),
            )
            for _ in range(cfg.num_blocks)
        )
        self.out = nn.Linear(h, out_dim)
        nn.init.xavier_uniform_(self.inp.weight)
        nn.init.xavier_uniform_(self.out.weight)
        nn.init.zeros_(self.inp.bias)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.inp(x)
        for block in self.blocks:
            x = x + block(x)
        return self.out(F.silu(x))


class GoalConditionedPolicy(nn.Module):
    """Base: encoders + state alignment + normaliser. Subclasses add the action head.

    ``forward(obs, goal, actions)`` returns the training loss ``(J, info)`` so DDP's hooks run;
    ``sample(obs, goal)`` returns un-normalised action chunks (B, horizon, action_dim).
    Images are float (B, 3, S, S) in [0, 1] at ``config.image_size`` (see :func:`preprocess_images`).
    """

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__()
        self.config = config
        self.uses_images = config.uses_images
        self.early = config.goal_fusion == "early"
        enc_cfg = dataclasses.replace(config.encoder, in_channels=6) if self.early else config.encoder
        self.encoder = ResNetEncoder(enc_cfg) if self.uses_images else None  # f_ψ, current state
        self.goal_encoder = (  # f_ψ'
            ResNetEncoder(config.encoder)
            if self.uses_images and not (config.shared_encoder or self.early)
            else None
        )
        self.wrist_encoder = ResNetEncoder(config.encoder) if config.wrist_camera else None
        d = config.encoder.out_dim
        self.alignment = (
            StateAlignment(d, config.alignment) if self.uses_images and config.sa_lambda > 0 else None
        )
        self.normalizer = ActionNormalizer(config)
        n_low = lowdim_dim(config.lowdim)
        mean = config.lowdim_mean if config.lowdim_mean is not None else [0.0] * n_low
        std = config.lowdim_std if config.lowdim_std is not None else [1.0] * n_low
        self.register_buffer("lowdim_mean", torch.tensor(mean, dtype=torch.float32), persistent=False)
        self.register_buffer("lowdim_std", torch.tensor(std, dtype=torch.float32), persistent=False)
        self.inference_dtype: torch.dtype | None = None
        """Autocast dtype of ``sample`` (``utils.inference_dtype``; ``factory.load_agent`` sets it)."""

    @property
    def feature_dim(self) -> int:
        return self.config.encoder.out_dim

    @property
    def cond_dim(self) -> int:
        """Width of the head's input: [z, ẑ] (two image features; one under early fusion), the wrist
        camera's feature when there is one, and the normalised lowdim vector."""
        n_img = 0 if not self.uses_images else (1 if self.early else 2)
        n_img += int(self.wrist_encoder is not None)
        return n_img * self.feature_dim + lowdim_dim(self.config.lowdim)

    def condition(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        lowdim: torch.Tensor | None,
        wrist: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(cond, z, ẑ): what the action head sees; z, ẑ are None for the state baseline."""
        parts: list[torch.Tensor] = []
        z = z_hat = None
        if self.uses_images:
            if obs is None or goal is None:
                raise ValueError("this policy needs obs and goal images")
            s = self.config.feature_scale
            if self.early:
                parts.append(s * F.normalize(self.encoder(torch.cat([obs, goal], dim=1)), dim=1))  # type: ignore[misc]
            else:
                z, z_hat = self.encode(obs, goal)
                parts += [s * z, s * z_hat]
            if self.wrist_encoder is not None:
                parts.append(s * F.normalize(self.wrist_encoder(wrist), dim=1))
        if self.config.lowdim:
            want = lowdim_dim(self.config.lowdim)
            if lowdim is None or lowdim.ndim != 2 or lowdim.shape[1] != want:
                got = None if lowdim is None else tuple(lowdim.shape)
                raise ValueError(f"lowdim: expected (B, {want}) for {self.config.lowdim}, got {got}")
            parts.append((lowdim.float() - self.lowdim_mean) / self.lowdim_std)
        return torch.cat(parts, dim=1), z, z_hat

    def encode(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z = f_ψ(x)/‖f_ψ(x)‖, ẑ = f_ψ'(x_goal)/‖f_ψ'(x_goal)‖ (GEVRM paper, Eq. 1), each (B, D)."""
        if self.encoder is None:
            raise ValueError("the state baseline has no image encoders")
        if self.early:
            raise ValueError("goal_fusion=early encodes image and goal together: there is no separate z, ẑ")
        z = F.normalize(self.encoder(obs), dim=1)
        genc = self.goal_encoder if self.goal_encoder is not None else self.encoder
        return z, F.normalize(genc(goal), dim=1)

    def alignment_loss(
        self, z: torch.Tensor | None, z_hat: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if self.alignment is None or z is None or z_hat is None:
            return self.lowdim_mean.new_zeros(()), {}
        return self.alignment(z, z_hat)

    def training_condition(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        actions: torch.Tensor,
        lowdim: torch.Tensor | None,
        wrist: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """What every head's ``forward`` starts with: check the batch, then (head input, J_ψ, its info)."""
        self._check(obs, goal, actions, lowdim=lowdim, wrist=wrist)
        cond, z, z_hat = self.condition(obs, goal, lowdim, wrist)
        sa, info = self.alignment_loss(z, z_hat)
        return cond, sa, info

    def postprocess(self, actions: torch.Tensor) -> torch.Tensor:
        """Execution-time action rule: snap the gripper to the dataset's open/closed values
        (CALVIN: calvin_agent's sign rule, < 0 -> -1 else +1)."""
        c = self.config
        gi = c.gripper_index
        if gi is None or not c.gripper_binarize:
            return actions
        out = actions.clone()
        g = actions[..., gi]
        is_open = g >= c.gripper_threshold if c.gripper_open > c.gripper_closed else g <= c.gripper_threshold
        out[..., gi] = torch.where(is_open, c.gripper_open, c.gripper_closed).to(actions.dtype)
        return out

    @torch.no_grad()
    def sample(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        steps: int | None = None,
        temperature: float = 1.0,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        lowdim: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Un-normalised action chunks (B, H, A) for (obs, goal) images (Eq. 6 for the diffusion head);
        ``wrist`` (B, 3, w, w) is the wrist camera's frame for a policy with ``wrist_camera``."""
        self._check(obs, goal, lowdim=lowdim, wrist=wrist)
        with inference_autocast(self.lowdim_mean.device, self.inference_dtype):
            cond, _, _ = self.condition(obs, goal, lowdim, wrist)
            return self.sample_from_cond(cond, steps, temperature, generator).float()

    def sample_from_cond(
        self,
        cond: torch.Tensor,
        steps: int | None = None,
        temperature: float = 1.0,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> torch.Tensor:
        """Each action head (DiffusionPolicy, MLPPolicy) turns the head input into action chunks."""
        raise NotImplementedError(f"{type(self).__name__} must implement sample_from_cond")

    def _check(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        actions: torch.Tensor | None = None,
        lowdim: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> None:
        s, w = self.config.image_size, self.config.wrist_size
        batch = None
        if self.uses_images:
            images = [("obs", obs, s), ("goal", goal, s)]
            if self.wrist_encoder is not None:
                images.append(("wrist", wrist, w))
            for name, x, size in images:
                if x is None or x.ndim != 4 or tuple(x.shape[1:]) != (3, size, size):
                    got = None if x is None else tuple(x.shape)
                    raise ValueError(f"{name}: expected (B, 3, {size}, {size}), got {got}")
            batch = obs.shape[0]  # type: ignore[union-attr]
            if self.wrist_encoder is not None and wrist.shape[0] != batch:  # type: ignore[union-attr]
                raise ValueError(f"wrist: {wrist.shape[0]} rows for {batch} observations")  # type: ignore[union-attr]
        elif lowdim is not None:
            batch = lowdim.shape[0]
        if actions is not None and batch is not None:
            want = (batch, self.config.horizon, self.config.action_dim)
            if tuple(actions.shape) != want:
                raise ValueError(f"actions: expected {want}, got {tuple(actions.shape)}")


class MLPPolicy(GoalConditionedPolicy):
    """a = MLP([z, ẑ, lowdim]), trained by regression (+ λ J_ψ).

    Same encoders and state alignment as the diffusion policy; the head is the same MLP-ResNet trunk
    regressing the (normalised) action chunk with a squared error summed over action dimensions (the
    scale of J_φ). One forward per query, no denoising loop. The "no SA" ablation is not this class:
    it is the diffusion policy with ``sa_lambda = 0``.
    """

    def __init__(self, config: PolicyModelConfig) -> None:
        super().__init__(config)
        self.head = MLPResNet(self.cond_dim, config.horizon * config.action_dim, config.score)

    def _predict(self, cond: torch.Tensor) -> torch.Tensor:
        return self.head(cond).view(cond.shape[0], self.config.horizon, self.config.action_dim)

    def forward(
        self,
        obs: torch.Tensor | None,
        goal: torch.Tensor | None,
        actions: torch.Tensor,
        lowdim: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cond, sa, info = self.training_condition(obs, goal, actions, lowdim, wrist)
        bc = ((self._predict(cond) - self.normalizer.normalize(actions)) ** 2).sum(-1).mean()
        return bc + self.config.sa_lambda * sa, {"bc_loss": bc.detach(), **info}

    @torch.no_grad()
    def sample_from_cond(self, cond: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        """Deterministic: ``steps``/``temperature``/``generator`` of ``sample`` are ignored."""
        clip = self.config.score.clip_sample
        return self.normalizer.unnormalize(self._predict(cond).clamp(-clip, clip))


__all__ = [
    "ActionNormalizer",
    "GoalConditionedPolicy",
    "MLPPolicy",
    "MLPResNet",
    "preprocess_images",
    "robot_delta",
]
