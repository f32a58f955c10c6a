"""Configuration of the GEVRM goal-guided policy: the network (saved in checkpoints) and the closed loop.

* :class:`PolicyModelConfig` (with :class:`ScoreNetConfig`) is the architecture and action handling of
  the goal-guided policy; training writes it as ``model`` into the checkpoint's config.json and
  :func:`gevrm_cli.policies.gevrm.factory.load_policy_model` rebuilds the network from it.
* :class:`GevrmPolicyConfig` is the test-time setting of Algorithm 1 (the ``gevrm eval --policy gevrm
  --checkpoint X.yaml`` file): which checkpoints, where goals come from, how often to re-plan.

GEVRM paper §4.2 (policy) and §4.3 / appendix "GEVRM test hyperparameters" (closed loop).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.algorithm1 import parse_goal_select, validate_algorithm1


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

    kind: Literal["diffusion", "mlp", "state", "state_diffusion"] = "diffusion"
    """diffusion (GEVRM), mlp (the deterministic baseline of the paper's Table 7), or a
    privileged-state behaviour-cloning baseline without images, on the ``lowdim`` vectors (e.g.
    robot_obs + scene_obs + task id): state (an MLP regressor) or state_diffusion (the DDPM head).
    It tells in minutes whether data and closed loop are sound."""
    encoder: ResNetConfig = field(default_factory=ResNetConfig)
    """Architecture of f_ψ and f_ψ'."""
    shared_encoder: bool = False
    """Use one encoder for current and goal state (the paper uses two)."""
    goal_fusion: Literal["late", "early"] = "late"
    """late: z and ẑ from separate encoders, joined in the head (the paper); early: observation and
    goal stacked into one 6-channel image for a single encoder (bridge_data_v2's goal-conditioned
    CALVIN policies); early has no ẑ, so it needs ``sa_lambda: 0``."""
    feature_scale: float = 1.0
    """Scale of the unit-norm z, ẑ in the head's input (state alignment still sees them unit-norm).
    1 is Eq. 1 as written; at sqrt(feature dim) each feature has the unit scale of the normalised
    lowdim and noisy-action inputs beside it."""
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
    wrist_camera: bool = False
    """Also read the gripper (wrist) camera of the current frame through an encoder of its own (the
    ``encoder`` architecture, not shared), its unit-norm feature joining the head's input. Off: the
    static camera only, as GEVRM; CALVIN's own baselines (GCBC, HULC) read both. There is no wrist
    goal: goals, oracle or planned, are static-camera frames."""
    wrist_size: int = 84
    """Square input resolution of the wrist camera (CALVIN rgb_gripper 84)."""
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
    robot_obs (15-d proprioception, its Euler angles as sin/cos: 18 inputs), robot_delta
    (robot_obs[t] - robot_obs[t-1], first 7 dims: the arm's last move, which exposes the unobserved
    target-pose lag of relative control; zero on the first frame of a subtask), and the privileged
    scene_obs (24-d, block angles as sin/cos: 33 inputs), block_offsets (each block's position minus
    the TCP's: 9 inputs, privileged), target_offset (the position of the block the task names minus the
    TCP's, and a flag that is 0 when the task names no block: 4 inputs, privileged, read from the task)
    and task (one-hot over the 34 CALVIN tasks, from the instruction)."""
    lowdim_mean: list[float] | None = None
    """Per-dimension mean of the concatenated lowdim vector (training fills it from the dataset)."""
    lowdim_std: list[float] | None = None
    """Per-dimension std of the concatenated lowdim vector."""

    @property
    def uses_images(self) -> bool:
        """False for the privileged-state baselines (kind state / state_diffusion)."""
        return self.kind not in ("state", "state_diffusion")

    def __post_init__(self) -> None:
        self.lowdim = list(self.lowdim)
        for key in self.lowdim:
            if key not in LOWDIM_DIMS:
                raise ValueError(f"lowdim={self.lowdim!r}: {key!r} is not one of {', '.join(LOWDIM_DIMS)}")
        if len(set(self.lowdim)) != len(self.lowdim):
            raise ValueError(f"lowdim={self.lowdim!r}: an input is listed twice")
        if not self.uses_images and not self.lowdim:
            raise ValueError(f"kind={self.kind} needs lowdim inputs, e.g. [robot_obs, scene_obs, task]")
        n_low = sum(LOWDIM_DIMS[k] for k in self.lowdim)
        for name in ("lowdim_mean", "lowdim_std"):
            v = getattr(self, name)
            if v is not None and len(v) != n_low:
                raise ValueError(
                    f"{name}: needs {n_low} values for lowdim={self.lowdim!r}, got {len(v)} (a policy "
                    "trained before angles were encoded as sin/cos: retrain it)"
                )
        if self.horizon < 1 or self.action_dim < 1 or self.image_size < 8:
            raise ValueError(
                f"horizon={self.horizon}, action_dim={self.action_dim}, image_size={self.image_size}"
            )
        if self.sa_lambda < 0:
            raise ValueError(f"sa_lambda={self.sa_lambda}: must be >= 0")
        if self.goal_fusion == "early" and self.sa_lambda > 0:
            raise ValueError("goal_fusion=early has no goal feature ẑ to align: set sa_lambda: 0")
        if self.goal_fusion == "early" and self.shared_encoder:
            raise ValueError("goal_fusion=early uses one encoder already: shared_encoder must be false")
        if self.feature_scale <= 0:
            raise ValueError(f"feature_scale={self.feature_scale}: must be > 0")
        if self.wrist_camera and not self.uses_images:
            raise ValueError(f"wrist_camera under kind={self.kind}: the state baselines read no images")
        if self.wrist_size < 8:
            raise ValueError(f"wrist_size={self.wrist_size}: must be >= 8")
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


LOWDIM_DIMS = {
    "robot_obs": 18,
    "robot_delta": 7,
    "scene_obs": 33,
    "block_offsets": 9,
    "target_offset": 4,
    "task": 34,
}
"""Size of each lowdim input as the network sees it (CALVIN layouts, docs/calvin.md §1.3, with every Euler
angle as sin/cos: robot_obs 15 → 18, scene_obs 24 → 33; 34 tasks)."""


def lowdim_dim(keys: list[str]) -> int:
    """Width of the concatenated lowdim vector for ``keys``."""
    return sum(LOWDIM_DIMS[k] for k in keys)


@dataclass
class GevrmPolicyConfig:
    """Test-time settings of GEVRM (appendix "GEVRM test hyperparameters")."""

    checkpoint: str = ""
    """Policy checkpoint (a `gevrm train policy` checkpoint or run folder)."""
    planner: str | None = None
    """Planner checkpoint (needed for goals=planner)."""
    goals: Literal["planner", "oracle"] = "planner"
    """planner: generated goals (GEVRM); oracle: frames of a recorded expert rollout (upper bound)."""
    replan_every: int = 20
    """L_test: control steps between goal generations (fixed_interval_number 20)."""
    condition_frames: int = 5
    """History frames given to the planner, in PIXEL frames (the paper's condition_frame_length 5).
    A stated reading: Open-Sora's ``condition_frame_length`` counts latent frames, so the paper's 5
    could mean 5 latents (17 pixel frames); we read 5 pixel frames = 2 latents (1 + 4k -> 1 + k)."""
    goal_frames: int = 51
    """Frames the planner generates in total, condition frames included (paper: 51, 15 latents)."""
    planner_steps: int | None = None
    """Planner sampling steps (None: the planner checkpoint's default; paper 50)."""
    cfg_scale: float | None = None
    """Planner text guidance scale (None: the planner's default)."""
    planner_size: int | None = None
    """Resize observations to this square size for the planner (None: the planner's training size;
    ``factory.load_agent`` fills it in from the planner checkpoint's ``clips.size``)."""
    plan_stride: int | None = None
    """Control steps between consecutive planner frames (None: the planner's training clips'
    ``frame_interval``, which ``factory.load_agent`` fills in; 1 for a planner that states none).
    Condition frames are taken this far apart and goal offsets (counted in control steps, as the policy
    was trained) are converted to generated-frame indices with it."""
    goal_offset: int = 0
    """Local step l tracks generated frame l + goal_offset (Algorithm 1: 0), for goal_select=next."""
    goal_select: str = "next"
    """Which frame of a plan is the goal: next | hold | final | offset:k (see ``agent``'s docstring)."""
    goal_residual: bool = False
    """Goals as the current frame plus the plan's change from it: x_t + (x̂_goal − x̂_t), both decoded
    by the planner's VAE (or ``oracle_vae``), so what the VAE cannot draw (small objects) comes from
    the camera, and only what the plan moves comes from the VAE."""
    ensemble: float | None = None
    """Temporal ensembling weight m (ACT: 0.01; weights exp(-m·i), i = 0 the oldest prediction);
    None executes ``action_chunk`` actions of each chunk open loop. Needs action_chunk = 1."""
    sampling_steps: int | None = None
    """Reverse diffusion steps of the policy (None: all K = 20 training steps)."""
    temperature: float = 1.0
    """Noise scale inside the policy sampler (Eq. 6: 1; SuSIE's CALVIN eval: 0)."""
    action_chunk: int = 1
    """Actions executed open loop per policy query (1–4, at most the model's horizon)."""
    oracle_max_steps: int = 360
    """Longest expert rollout recorded for goals=oracle (CALVIN EP_LEN)."""
    oracle_vae: str | None = None
    """goals=oracle only: show the oracle's goal frames as this VAE (a `gevrm train vae` or planner
    checkpoint) decodes them, in a goal_frames clip at ``oracle_vae_interval`` steps: the closed-loop
    ceiling of goals drawn by that VAE, which tells the VAE's share of a planner's failure apart."""
    oracle_vae_interval: int = 4
    """Control steps between the frames of the clip ``oracle_vae`` decodes (the planner's spacing)."""
    oracle_perturbed: bool = False
    """goals=oracle under an image perturbation: show the goal frames through the subtask's own
    perturbation draw, as a planner that sees the perturbed camera would ideally draw them. Off, the
    goals are the clean camera's, so a shifted or rotated observation also disagrees with its goal."""
    seed: int = 0
    """Seed of the planner and policy samplers (reset per chain by seed())."""
    device: str = "cpu"
    """torch device of both networks."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Autocast of planner and policy sampling: auto is bf16 on CUDA (the paper's Table 6) and fp32 on
    CPU; TF32 matmuls are on whenever the device is CUDA."""
    t5_path: str | None = None
    """The planner's T5 folder on this machine (None: the path its checkpoint recorded); loaded only for
    an instruction that the text cache lacks."""
    text_cache: str | None = None
    """Instruction-embedding cache (None: ``text_cache.safetensors`` of the planner's run folder, which
    `gevrm train planner` writes with its training instructions and CALVIN's 34 validation ones)."""
    text_device: str = "auto"
    """Where T5 runs when it is needed: auto (this process's GPU, else cpu), cpu, cuda, cuda:N."""
    text_dtype: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    """T5's weight dtype: auto is bf16 on CUDA, fp32 on CPU."""

    def __post_init__(self) -> None:
        if self.replan_every < 1 or self.action_chunk < 1 or self.oracle_max_steps < 1:
            raise ValueError("replan_every, action_chunk and oracle_max_steps must be >= 1")
        if self.condition_frames < 1 or self.goal_frames <= self.condition_frames:
            raise ValueError(
                f"goal_frames={self.goal_frames}, condition_frames={self.condition_frames}: "
                "need 1 <= condition_frames < goal_frames"
            )
        if self.goal_offset < 0 or self.temperature < 0:
            raise ValueError("goal_offset and temperature must be >= 0")
        parse_goal_select(self.goal_select)
        if self.ensemble is not None and (self.ensemble < 0 or self.action_chunk != 1):
            raise ValueError(f"ensemble={self.ensemble}: needs ensemble >= 0 and action_chunk=1")
        if self.oracle_vae is not None and self.goals != "oracle":
            raise ValueError(f"oracle_vae under goals: {self.goals}: it applies only to goals: oracle")
        if self.oracle_perturbed and self.goals != "oracle":
            raise ValueError(f"oracle_perturbed under goals: {self.goals}: it applies only to goals: oracle")
        if self.oracle_vae_interval < 1:
            raise ValueError(f"oracle_vae_interval={self.oracle_vae_interval}: must be >= 1")
        if self.goals != "planner":  # no planner runs: a planner setting here would be silently ignored
            planner_only = ("planner", "t5_path", "text_cache", "text_device", "text_dtype", "planner_steps",
                            "cfg_scale")  # fmt: skip
            given = [k for k in planner_only if getattr(self, k) != self.__dataclass_fields__[k].default]
            if given:
                raise ValueError(
                    f"planner settings under goals: {self.goals} ({', '.join(given)}): they apply only to "
                    "goals: planner; drop them or set goals: planner"
                )
        if self.goal_residual and self.goals == "oracle" and self.oracle_vae is None:
            raise ValueError(
                "goal_residual under goals: oracle needs oracle_vae (real frames have no VAE error)"
            )
        if self.goals == "planner":  # Algorithm 1 must never run past its plan (a clamped goal)
            validate_algorithm1(self.goal_frames, self.condition_frames, self.replan_every, self.goal_offset,
                                self.goal_select, self.plan_stride or 1)  # fmt: skip
        elif self.plan_stride is not None and self.plan_stride < 1:
            raise ValueError(f"plan_stride={self.plan_stride}: must be >= 1")

    def goal_steps_ahead(self, since_plan: int) -> int | None:
        """Control steps after the plan's start whose frame is the goal at local step ``since_plan``
        (None: the plan's last frame)."""
        select, k = parse_goal_select(self.goal_select)
        return {
            "next": since_plan + 1 + self.goal_offset,
            "offset": since_plan + k,
            "hold": self.replan_every,
            "final": None,
        }[select]

    def goal_index(self, since_plan: int, n_future: int, stride: int = 1) -> int:
        """Index into the plan's future frames of the goal at local step ``since_plan`` (clamped)."""
        ahead = self.goal_steps_ahead(since_plan)
        if ahead is None:
            return n_future - 1
        j = -(-ahead // stride) - 1  # the first generated frame at or after that step
        return max(0, min(j, n_future - 1))


__all__ = [
    "LOWDIM_DIMS",
    "GevrmPolicyConfig",
    "PolicyModelConfig",
    "ScoreNetConfig",
    "lowdim_dim",
    "parse_goal_select",
]
