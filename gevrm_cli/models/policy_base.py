"""What the goal-guided policies share: config, state encoders f_ψ / f_ψ', state alignment, action normaliser.

GEVRM paper §4.2: the current static-camera RGB image ``x`` and the goal image ``x_goal`` go through
*separate* ResNet-34 encoders ``f_ψ`` and ``f_ψ'`` (late fusion; the bridge policy instead stacks
obs and goal into one 6-channel input), are L2-normalised to ``z`` and ``ẑ`` (Eq. 1), aligned by
prototype contrastive learning (Eq. 3), and decoded into an action chunk. The training objective
is ``J = J_φ + λ J_ψ`` (Eq. 5); ``sa_lambda = 0`` is the "no SA" ablation (no prototypes built).

Actions: CALVIN relative actions are used as they are (``action_norm="none"``, gripper ±1, the sign
taken at execution); Bridge/teleop actions are normalised by the dataset statistics
(``action_norm="normal"``), which are stored in this config and therefore travel in the checkpoint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gevrm_cli.models.alignment import AlignmentConfig, StateAlignment
from gevrm_cli.models.resnet import ResNetConfig, ResNetEncoder


@dataclass
class ScoreNetConfig:
    """DDPM and score network (GEVRM appendix "Goal-guided policy training hyperparameters")."""

    diffusion_steps: int = 20
    """K, the number of diffusion steps."""
    beta_schedule: Literal["cosine", "linear"] = "cosine"
    """Noise schedule (cosine: Nichol & Dhariwal 2021, s = 0.008)."""
    time_dim: int = 32
    """Learnable Fourier time features."""
    num_blocks: int = 3
    """MLP-ResNet blocks."""
    hidden_dim: int = 256
    """MLP-ResNet width (each block expands to 4x inside)."""
    dropout: float = 0.1
    """Dropout at the start of each block."""
    use_layer_norm: bool = True
    """LayerNorm inside each block."""
    clip_sample: float = 2.0
    """Clip the sample to ±this after every reverse step (jaxrl_m: ±2)."""
    clip_target: Literal["sample", "x0"] = "sample"
    """What the sampler clips to ±clip_sample: sample (jaxrl_m: x_{k-1} after every step) or x0 (the
    predicted clean chunk, then the posterior mean; DDPM/diffusers). With the cosine schedule's last
    β = 0.999 the first reverse step divides ε̂'s error by √0.001; x0 clipping damps it by √ᾱ_{k-1}."""
    noise_samples: int = 1
    """Noise draws (k, ε) per training sample, sharing one encoder pass (jaxrl_m: 1). More draws give
    the score network more gradient signal per (costly) image encoding: short CPU runs need it."""

    def __post_init__(self) -> None:
        if self.diffusion_steps < 1:
            raise ValueError(f"diffusion_steps={self.diffusion_steps}: must be >= 1")
        if self.time_dim < 2 or self.time_dim % 2:
            raise ValueError(f"time_dim={self.time_dim}: must be even and >= 2")
        if self.clip_target not in ("sample", "x0"):
            raise ValueError(f"clip_target={self.clip_target!r}: must be sample or x0")
        if self.noise_samples < 1:
            raise ValueError(f"noise_samples={self.noise_samples}: must be >= 1")
        if self.num_blocks < 0 or self.hidden_dim < 1 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("num_blocks >= 0, hidden_dim >= 1 and 0 <= dropout < 1 required")


@dataclass
class PolicyModelConfig:
    """Architecture + action handling of a goal-guided policy; saved as config.json in checkpoints."""

    kind: Literal["diffusion", "mlp", "state"] = "diffusion"
    """diffusion (GEVRM), mlp (the deterministic baseline of the paper's Table 7), or state: a
    privileged-state behaviour-cloning baseline (no images: an MLP on the ``lowdim`` vectors, e.g.
    robot_obs + scene_obs + task id). It tells in minutes whether data and closed loop are sound."""
    encoder: ResNetConfig = field(default_factory=ResNetConfig)
    """Architecture of f_ψ and f_ψ'."""
    shared_encoder: bool = False
    """Use one encoder for current and goal state (the paper uses two)."""
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    """State alignment (prototypes, Sinkhorn)."""
    sa_lambda: float = 1.0
    """λ in J = J_φ + λ J_ψ (Eq. 5); 0 is the "no SA" ablation."""
    score: ScoreNetConfig = field(default_factory=ScoreNetConfig)
    """Score network / MLP head (the MLP reuses the MLP-ResNet trunk without time or noise inputs)."""
    action_dim: int = 7
    """Action size (CALVIN: 6 relative EE + gripper)."""
    horizon: int = 4
    """Predicted action chunk length (SuSIE CALVIN act_pred_horizon 4; 1 for Bridge)."""
    image_size: int = 200
    """Square input resolution of the static camera (CALVIN rgb_static 200)."""
    action_norm: Literal["none", "normal"] = "none"
    """none: CALVIN relative actions as they are; normal: (a - mean) / std with the dataset stats."""
    action_mean: list[float] | None = None
    """Per-dimension action mean (from the dataset stats at ingest) for action_norm=normal."""
    action_std: list[float] | None = None
    """Per-dimension action std for action_norm=normal."""
    gripper_index: int | None = 6
    """Which action dimension is the gripper (None: no gripper)."""
    gripper_binarize: bool = True
    """At execution, snap the gripper to ``gripper_open`` / ``gripper_closed`` at ``gripper_threshold``."""
    gripper_from_dataset: bool = True
    """Training takes open/closed/threshold from the dataset's ``action_space`` gripper convention and
    refuses binarisation when the dataset states none; false: use the three values below as given."""
    gripper_open: float = 1.0
    """Gripper value meaning open (CALVIN +1; Bridge 1; UR5 teleop 0). Stored in the checkpoint."""
    gripper_closed: float = -1.0
    """Gripper value meaning closed (CALVIN -1; Bridge 0; UR5 teleop 1)."""
    gripper_threshold: float = 0.0
    """Values on the open side of this (inclusive) become ``gripper_open`` (CALVIN: >= 0 is open)."""
    lowdim: list[str] = field(default_factory=list)
    """Vector inputs concatenated to [z, ẑ] (the paper: none, one static image). Any of
    robot_obs (15-d proprioception), robot_delta (robot_obs[t] - robot_obs[t-1], first 7 dims: the
    arm's last move, which exposes the unobserved target-pose lag of relative control), and the
    privileged scene_obs (24-d) and task (one-hot over the 34 CALVIN tasks, from the instruction)."""
    lowdim_mean: list[float] | None = None
    """Per-dimension mean of the concatenated lowdim vector (training fills it from the dataset)."""
    lowdim_std: list[float] | None = None
    """Per-dimension std of the concatenated lowdim vector."""

    def __post_init__(self) -> None:
        self.lowdim = list(self.lowdim)
        for key in self.lowdim:
            if key not in LOWDIM_DIMS:
                raise ValueError(f"lowdim={self.lowdim!r}: {key!r} is not one of {', '.join(LOWDIM_DIMS)}")
        if len(set(self.lowdim)) != len(self.lowdim):
            raise ValueError(f"lowdim={self.lowdim!r}: an input is listed twice")
        if self.kind == "state" and not self.lowdim:
            raise ValueError("kind=state needs lowdim inputs, e.g. [robot_obs, scene_obs, task]")
        n_low = sum(LOWDIM_DIMS[k] for k in self.lowdim)
        for name in ("lowdim_mean", "lowdim_std"):
            v = getattr(self, name)
            if v is not None and len(v) != n_low:
                raise ValueError(f"{name}: needs {n_low} values for lowdim={self.lowdim!r}, got {len(v)}")
        if self.horizon < 1 or self.action_dim < 1 or self.image_size < 8:
            raise ValueError(
                f"horizon={self.horizon}, action_dim={self.action_dim}, image_size={self.image_size}"
            )
        if self.sa_lambda < 0:
            raise ValueError(f"sa_lambda={self.sa_lambda}: must be >= 0")
        # action_norm=normal with no stats yet is allowed: training fills them from the dataset.
        if (self.action_mean is None) != (self.action_std is None):
            raise ValueError("action_mean and action_std must be given together")
        for name in ("action_mean", "action_std"):
            v = getattr(self, name)
            if v is not None and len(v) != self.action_dim:
                raise ValueError(f"{name}={v!r}: needs {self.action_dim} values")
        if self.action_std is not None and min(self.action_std) <= 0:
            raise ValueError(f"action_std={self.action_std!r}: must be > 0")
        if self.gripper_index is not None and not 0 <= self.gripper_index < self.action_dim:
            raise ValueError(f"gripper_index={self.gripper_index}: outside 0..{self.action_dim - 1}")
        lo, hi = sorted((self.gripper_open, self.gripper_closed))
        if self.gripper_binarize and not lo < self.gripper_threshold < hi:
            raise ValueError(
                f"gripper_threshold={self.gripper_threshold}: must lie strictly between gripper_open "
                f"{self.gripper_open} and gripper_closed {self.gripper_closed}"
            )


LOWDIM_DIMS = {"robot_obs": 15, "robot_delta": 7, "scene_obs": 24, "task": 34}
"""Size of each lowdim input (CALVIN layouts, calvin.md §1.3; 34 tasks)."""


def lowdim_dim(keys: list[str]) -> int:
    return sum(LOWDIM_DIMS[k] for k in keys)


def robot_delta(robot_obs: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """The arm's last move: first 7 dims of robot_obs[t] - robot_obs[t-1], Euler angles wrapped to ±π."""
    d = np.asarray(robot_obs[:7], dtype=np.float64) - np.asarray(prev[:7], dtype=np.float64)
    d[3:6] = (d[3:6] + np.pi) % (2 * np.pi) - np.pi
    return d.astype(np.float32)


def task_one_hot(task: str) -> np.ndarray:
    """One-hot over the 34 CALVIN tasks (zeros for an unknown or empty task)."""
    from gevrm_cli.task_table import TASK_NAMES

    v = np.zeros(len(TASK_NAMES), np.float32)
    if task in TASK_NAMES:
        v[TASK_NAMES.index(task)] = 1.0
    return v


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
        self.uses_images = config.kind != "state"
        self.encoder = ResNetEncoder(config.encoder) if self.uses_images else None  # f_ψ, current state
        self.goal_encoder = (  # f_ψ'
            ResNetEncoder(config.encoder) if self.uses_images and not config.shared_encoder else None
        )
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

    @property
    def feature_dim(self) -> int:
        return self.config.encoder.out_dim

    @property
    def cond_dim(self) -> int:
        """Width of the head's input: [z, ẑ] (two image features) plus the normalised lowdim vector."""
        return (2 * self.feature_dim if self.uses_images else 0) + lowdim_dim(self.config.lowdim)

    def condition(
        self, obs: torch.Tensor | None, goal: torch.Tensor | None, lowdim: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """(cond, z, ẑ): what the action head sees; z, ẑ are None for the state baseline."""
        parts: list[torch.Tensor] = []
        z = z_hat = None
        if self.uses_images:
            if obs is None or goal is None:
                raise ValueError("this policy needs obs and goal images")
            z, z_hat = self.encode(obs, goal)
            parts += [z, z_hat]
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
        z = F.normalize(self.encoder(obs), dim=1)
        genc = self.goal_encoder if self.goal_encoder is not None else self.encoder
        return z, F.normalize(genc(goal), dim=1)

    def alignment_loss(
        self, z: torch.Tensor | None, z_hat: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if self.alignment is None or z is None or z_hat is None:
            return self.lowdim_mean.new_zeros(()), {}
        return self.alignment(z, z_hat)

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
    ) -> torch.Tensor:
        """Un-normalised action chunks (B, H, A) for (obs, goal) images (Eq. 6 for the diffusion head)."""
        self._check(obs, goal, lowdim=lowdim)
        cond, _, _ = self.condition(obs, goal, lowdim)
        return self.sample_from_cond(cond, steps, temperature, generator)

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
    ) -> None:
        s = self.config.image_size
        batch = None
        if self.uses_images:
            for name, x in (("obs", obs), ("goal", goal)):
                if x is None or x.ndim != 4 or tuple(x.shape[1:]) != (3, s, s):
                    got = None if x is None else tuple(x.shape)
                    raise ValueError(f"{name}: expected (B, 3, {s}, {s}), got {got}")
            batch = obs.shape[0]  # type: ignore[union-attr]
        elif lowdim is not None:
            batch = lowdim.shape[0]
        if actions is not None and batch is not None:
            want = (batch, self.config.horizon, self.config.action_dim)
            if tuple(actions.shape) != want:
                raise ValueError(f"actions: expected {want}, got {tuple(actions.shape)}")


def build_policy_model(config: PolicyModelConfig) -> GoalConditionedPolicy:
    """The model class for ``config.kind`` (plain mapping, no registry)."""
    from gevrm_cli.models.diffusion_policy import DiffusionPolicy
    from gevrm_cli.models.mlp_policy import MLPPolicy

    # the state baseline is the MLP head without image encoders (a deterministic BC regressor)
    return {"diffusion": DiffusionPolicy, "mlp": MLPPolicy, "state": MLPPolicy}[config.kind](config)


__all__ = [
    "LOWDIM_DIMS",
    "ActionNormalizer",
    "GoalConditionedPolicy",
    "MLPResNet",
    "PolicyModelConfig",
    "ScoreNetConfig",
    "build_policy_model",
    "lowdim_dim",
    "preprocess_images",
    "robot_delta",
    "task_one_hot",
]
