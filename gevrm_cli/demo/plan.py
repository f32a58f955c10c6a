"""What `gevrm demo` runs: its configuration, the stages (commands, upstream stages, CPU cores)
and the closed-loop settings written next to them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gevrm_cli.config import read_recipe
from gevrm_cli.demo.pipeline import Stage
from gevrm_cli.errors import GevrmError


@dataclass
class DemoConfig:
    """What `gevrm demo` runs. Defaults: the 30-minute run on 2 CPU cores; ``budget="long"`` the 2-hour
    one; ``quick`` is a smoke run. Training data are expert chains from CALVIN's evaluation start
    states (`gevrm collect --mode chains`): on this budget, play data covers each task about once per
    scene and no learned policy solved a subtask from it."""

    out: Path = Path("runs/demo")
    quick: bool = False
    """Smoke run (< 5 min): every stage on a tiny budget; numbers are not meaningful."""
    budget: str = "default"
    """default (<= 30 min on 2 cores: scene A) or long (<= 2 h: scenes A, B, C, and held-out scene D)."""
    workers: int = 2
    """CPU cores the demo keeps busy: stages run concurrently up to this many (one torch thread
    each for training: on 2 cores two 1-thread trainings finish sooner than two 2-thread ones in turn)."""
    recipes: Path | None = None
    """Folder with vae_frames.yaml, vae_clips.yaml, planner_latents.yaml, policy.yaml and
    policy_state.yaml (default: recipes/minicalvin)."""
    train_scenes: str = "A"
    """Scenes the training chains are collected in."""
    chains_per_scene: int = 90
    """Expert chains (up to 5 subtasks each) collected per training scene."""
    action_noise: float = 0.0
    """DART-style noise on the training chains' executed actions (`gevrm collect --action-noise`)."""
    heldout_episodes: int = 2
    """Scene-D play episodes for goal generation and metrics."""
    image_size: int = 64
    """Static camera side (px) for collection, training and evaluation."""
    vae_frames_steps: int = 1000
    """Steps of the VAE's first stage: its 2D encoder/decoder on single frames (vae_frames.yaml)."""
    vae_frames_lr: float | None = None
    """Learning rate of the first stage (None: vae_frames.yaml's 3e-3). Long budget: 1.5e-3; at 3e-3 its
    2000-step run on three scenes diverged at step 425 (latent MSE 0.1 to 5e6; `train.divergence_factor`
    stopped it)."""
    vae_steps: int = 300
    """Steps of its second stage: the temporal VAE on clips, 2D frozen (vae_clips.yaml)."""
    planner_steps: int = 3000
    """Planner steps on the pre-encoded latents (planner_latents.yaml: batch 32)."""
    policy_steps: int = 4000  # the CPU recipe's steps (README "What the policies need": 2000 left it short)
    state_steps: int = 3000
    chains: int = 50
    """Evaluation chains per arm (50: a Wilson 95 % interval of about ±13 points at 30 % success)."""
    envs_per_worker: int = 4
    """Envs each evaluation worker steps in lockstep (one batched policy forward for all of them)."""
    eval_scene: str = "A"
    """Scene of the main evaluation (a training scene; generalisation is what heldout_scene measures)."""
    heldout_scene: str | None = None
    """Also evaluate the oracle-goal and GEVRM policies here (long budget: D, never seen in training)."""
    planner_cfg_scale: float | None = None
    """Text guidance of the planner-goal arms (None: the planner's own, planner_latents.yaml's 2.0).
    Long budget: 4.0, which the three-scene planner gained from and the one-scene planner did not
    (README "`gevrm demo --budget long`")."""
    ep_len: int = 360
    """Steps per subtask in evaluation (CALVIN: 360; --quick uses fewer, labelled in the report)."""
    generate_samples: int = 8
    robustness: bool = False
    """Also run the paper's Table 3/8 comparison: GEVRM, the oracle-goal policy and the state-alignment
    twins (:func:`sa_ablation`), each clean and under the five perturbations, paired."""
    tables: bool = False
    """Also run the ablations and sweeps of the paper's tables (recipes/README.md): the robustness
    comparison, the MLP policy under the five perturbations, planner sampling steps 50/40/30/20/10
    (Table 6) and open-loop action steps 1–4 (Table 7) on the noise arm."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.budget not in ("default", "long"):
            raise GevrmError(f"--budget {self.budget!r}: expected default or long")
        if self.workers < 1:
            raise GevrmError(f"--workers {self.workers}: the demo needs at least one CPU core")
        self.robustness = self.robustness or self.tables
        if self.budget == "long":
            self.train_scenes, self.chains_per_scene, self.heldout_scene = "A,B,C", 100, "D"
            # 12000 policy steps: as many passes over the 3.3x larger data as the default's 4000
            # (README "What the policies need": passes, not data, are what the visual policy lacks)
            self.vae_frames_steps, self.vae_steps, self.planner_steps = 2000, 600, 6000
            self.vae_frames_lr, self.planner_cfg_scale = 1.5e-3, 4.0
            self.policy_steps, self.state_steps = 12000, 5000
            self.chains = 50
        if self.quick:
            self.chains_per_scene, self.heldout_episodes = 1, 1
            self.vae_frames_steps, self.vae_steps, self.planner_steps = 10, 10, 10
            self.policy_steps, self.state_steps = 10, 10
            self.chains, self.ep_len, self.generate_samples = 1, 60, 2


def default_recipes() -> Path:
    here = Path(__file__).resolve().parents[2] / "recipes" / "minicalvin"
    if not (here / "policy.yaml").exists():
        raise GevrmError(f"{here}: recipes not found; run from a gevrm source checkout or pass --recipes DIR")
    return here


PLANNER_RECIPE = "planner_latents.yaml"
GEVRM_POLICY = "policy_gevrm"
"""The policy of the planner-goal arms: trained with half its goals decoded by the demo's VAE
(``dataset.goal_recon``), as the planner's goals are; the oracle-goal arm keeps ``policy``, trained on
real frames (README "What caps GEVRM's goals": 12/50 first subtasks against 7/50 with planner goals)."""
GOAL_RECON = ["--set", "dataset.goal_recon.vae=vae"]


def planner_clips(r: Path) -> list[str]:
    """``--set clips.*`` flags that make `gevrm encode` write the clips the planner recipe trains on."""
    clips = read_recipe(r / PLANNER_RECIPE).get("clips") or {}
    # --set values are read as YAML: JSON spells true, null and numbers the way YAML reads them back
    return [
        a
        for k, v in clips.items()
        for a in ("--set", f"clips.{k}={v if isinstance(v, str) else json.dumps(v)}")
    ]


def recipe_file(name: str) -> str:
    """The eval recipe of demo arm ``name``, in the run folder (:func:`write_eval_recipe` writes it)."""
    return f"eval-{name}.yaml"


def _eval_stage(cfg: DemoConfig, name: str, recipe: str | None, scene: str, after: tuple[str, ...],
                perturb: str = "none", description: str = "", extra: list[str] | None = None,
                cpus: int = 1) -> Stage:  # fmt: skip
    """``gevrm eval`` of ``recipe`` (an eval recipe in the run folder; None: the scripted expert) on
    ``cpus`` workers."""
    policy = ["--policy", "expert"] if recipe is None else ["--recipe", recipe]
    workers = min(cpus, cfg.workers)
    return Stage(
        f"eval-{name}",
        ["eval", *policy, "--chains", str(cfg.chains), "--scene", scene, "--static-size", str(cfg.image_size),
         "--gripper-size", "32", "--ep-len", str(cfg.ep_len), "--perturb", perturb, "--out", f"eval/{name}",
         "--workers", str(workers), "--envs-per-worker", str(cfg.envs_per_worker), "--seed", str(cfg.seed),
         *(extra or [])],
        [f"eval/{name}/results.json"],
        description,
        after=after,
        inputs=(recipe,) if recipe else (),
        cpus=workers,
        resumable=True,
    )  # fmt: skip


def plan(cfg: DemoConfig) -> list[Stage]:
    """The commands of the demo, in priority order (paths relative to the run folder).

    Upstream stages are named explicitly; the critical path (data → VAE → planner → GEVRM eval)
    comes first in each tier, so the scheduler fills the other core with the policies and evals."""
    r = (cfg.recipes or default_recipes()).resolve()
    px = str(cfg.image_size)
    cam = ["--static-size", px, "--gripper-size", "32"]
    seed = ["--seed", str(cfg.seed)]
    arms = "none" if cfg.quick else "all"
    both = min(2, cfg.workers)

    def train(kind: str, name: str, recipe: str, steps: int, after: tuple[str, ...],
              extra: list[str] | None = None, data: str = "data/train.h5") -> Stage:  # fmt: skip
        return Stage(
            f"train-{name.replace('_', '-')}",
            ["train", kind, "--recipe", str(r / recipe), "--data", data, *(extra or []),
             "--out", name, "--steps", str(steps), *seed],
            [f"{name}/checkpoints/last"],
            resume_dir=name,
            after=after,
            inputs=(str(r / recipe),),
        )  # fmt: skip

    stages = [
        Stage(
            "collect",
            ["collect", "--scenes", cfg.train_scenes, "--mode", "chains", "--episodes", str(cfg.chains_per_scene),
             "--tasks-per-episode", "5", "--out", "data/train", "--workers", str(cfg.workers), *cam, *seed,
             *(["--action-noise", str(cfg.action_noise)] if cfg.action_noise else [])],
            ["data/train/training/ep_start_end_ids.npy"],
            f"expert chains from CALVIN's start states on scenes {cfg.train_scenes}",
            cpus=cfg.workers,
            resumable=True,
        ),
        Stage(
            "collect-heldout",
            ["collect", "--scenes", "D", "--episodes", str(cfg.heldout_episodes), "--split", "validation",
             "--out", "data/d", "--workers", str(cfg.workers), *cam, "--seed", str(cfg.seed + 1000)],
            ["data/d/validation/ep_start_end_ids.npy"],
            "held-out expert play on scene D",
            cpus=cfg.workers,
            resumable=True,
        ),
        Stage("ingest", ["ingest", "calvin", "data/train/training", "--out", "data/train.h5", "--overwrite"],
              ["data/train.h5"], after=("collect",)),
        Stage("ingest-heldout", ["ingest", "calvin", "data/d/validation", "--out", "data/d.h5", "--overwrite"],
              ["data/d.h5"], after=("collect-heldout",)),
        train("vae", "vae_frames", "vae_frames.yaml", cfg.vae_frames_steps, ("ingest",),
              ["--set", f"train.lr={cfg.vae_frames_lr}"] if cfg.vae_frames_lr else None),
        train("policy", "policy", "policy.yaml", cfg.policy_steps, ("ingest",)),
        train("vae", "vae", "vae_clips.yaml", cfg.vae_steps, ("train-vae-frames",), ["--init", "vae_frames"]),
        Stage("encode",
              ["encode", "vae", "--data", "data/train.h5", "--out", "latents.h5", *planner_clips(r), *seed,
               "--overwrite"],
              ["latents.h5"], "the planner's training clips, VAE-encoded once", after=("train-vae",),
              inputs=(str(r / PLANNER_RECIPE),)),
        train("policy", GEVRM_POLICY, "policy.yaml", cfg.policy_steps, ("ingest", "train-vae"), GOAL_RECON),
        train("planner", "planner", PLANNER_RECIPE, cfg.planner_steps, ("encode",), data="latents.h5"),
        train("policy", "policy_state", "policy_state.yaml", cfg.state_steps, ("ingest",)),
        Stage(
            "generate",
            ["generate", "--planner", "planner", "--data", "data/d.h5", "--out", "goals.h5", "--max-samples",
             str(cfg.generate_samples), *seed, "--overwrite"],
            ["goals.h5"],
            "goal videos for held-out scene-D episodes",
            after=("train-planner", "ingest-heldout"),
        ),
        _eval_stage(cfg, "gevrm", recipe_file("gevrm"), cfg.eval_scene, ("train-policy-gevrm", "train-planner"),
                    arms if cfg.robustness else "none",
                    "GEVRM closed loop (planner goals)" + (", clean and under each perturbation" if cfg.robustness else ""),
                    ["--video", "videos", "--video-count", "1"], cpus=both),
        _eval_stage(cfg, "state", recipe_file("state"), cfg.eval_scene, ("train-policy-state",),
                    description="privileged-state behaviour cloning (robot_obs + scene_obs + task): is the loop sound?"),
        _eval_stage(cfg, "oracle-goals", recipe_file("oracle-goals"), cfg.eval_scene, ("train-policy",),
                    arms if cfg.robustness else "none",
                    "the visual policy with the subtask's final expert frame as goal (its upper bound)",
                    cpus=both if cfg.robustness else 1),
        _eval_stage(cfg, "expert", None, cfg.eval_scene, (), description="the scripted expert (upper bound)"),
        Stage("metrics", ["metrics", "goals.h5", "--metrics", "ssim,psnr", "--out", "metrics.json", "--force"],
              ["metrics.json"], after=("generate",)),
        *goal_quality_stages(cfg),
        Stage("viz", ["viz", "goals", "goals.h5", "--save", "goals.rrd"], ["goals.rrd"],
              "generated vs real goals in rerun", after=("generate",)),
    ]  # fmt: skip
    if cfg.heldout_scene:
        for name, after in (
            ("oracle-goals", ("train-policy",)),
            ("gevrm", ("train-policy-gevrm", "train-planner")),
        ):
            stages.append(
                _eval_stage(cfg, f"{name}-{cfg.heldout_scene.lower()}", recipe_file(name), cfg.heldout_scene, after,
                            description=f"{name} on held-out scene {cfg.heldout_scene}", cpus=both)
            )  # fmt: skip
    return stages + (table_stages(cfg, r) if cfg.robustness else [])


GOAL_QUALITY = {  # report key: (generated-goals file, dataset, extra generate flags)
    "vae-train": ("recon_train.h5", "data/train.h5", ("--reconstruct",)),
    "planner-train": ("goals_train.h5", "data/train.h5", ()),
    "vae-heldout": ("recon_d.h5", "data/d.h5", ("--reconstruct",)),
    "copy-train": ("copy_train.h5", "data/train.h5", ("--copy-last",)),
    "copy-heldout": ("copy_d.h5", "data/d.h5", ("--copy-last",)),
}
"""Goal quality split by source (the VAE's reconstruction vs the planner's prediction) and by scene
(training vs held-out D; the planner on held-out D is the ``metrics`` stage): which one to fix. The
last condition frame repeated is the bar a prediction must clear."""


def goal_quality_stages(cfg: DemoConfig) -> list[Stage]:
    """generate (or --reconstruct) and SSIM/PSNR for each entry of :data:`GOAL_QUALITY`."""
    stages = []
    for key, (out, data, flags) in GOAL_QUALITY.items():
        upstream = "ingest-heldout" if data == "data/d.h5" else "ingest"
        name = out.removesuffix(".h5")
        stages += [
            Stage(f"generate-{key}",
                  ["generate", "--planner", "planner", "--data", data, "--out", out, "--max-samples",
                   str(cfg.generate_samples), "--seed", str(cfg.seed), "--overwrite",
                   *flags],
                  [out], f"goal quality: {key}", after=("train-planner", upstream)),
            Stage(f"metrics-{key}", ["metrics", out, "--metrics", "ssim,psnr", "--out", f"metrics_{name}.json",
                                     "--force"], [f"metrics_{name}.json"], after=(f"generate-{key}",)),
        ]  # fmt: skip
    return stages


def write_eval_recipe(run_dir: Path, name: str = "gevrm", policy: str | None = None,
                      planner_settings: dict[str, Any] | None = None, **settings: Any) -> Path:  # fmt: skip
    """The eval recipe `gevrm eval --recipe` reads for arm ``name``: a ``policy:`` block with the gevrm
    policy run ``policy`` (default: ``policy_gevrm`` under planner goals, else ``policy``) and its
    closed-loop settings (Algorithm 1, paper test hyperparameters), the planner and
    ``planner_settings`` only under goals: planner.

    Rewritten only when its text changes, so an unchanged file keeps its stages' cache keys."""
    import yaml

    p = run_dir / recipe_file(name)
    planned = settings.get("goals", "planner") == "planner"
    settings = {"goals": "planner", **DEMO_AGENT, **((planner_settings or {}) if planned else {}), **settings}
    settings = {k: v for k, v in settings.items() if v is not None}  # None: the agent's default (off)
    policy = policy or (GEVRM_POLICY if settings["goals"] == "planner" else "policy")
    block: dict[str, Any] = {"name": "gevrm", "checkpoint": str(run_dir / policy / "checkpoints" / "last"),
                             "goals": settings.pop("goals")}  # fmt: skip
    if block["goals"] == "planner":  # a planner under other goals is refused (GevrmPolicyConfig)
        block["planner"] = str(run_dir / "planner" / "checkpoints" / "last")
    text = yaml.safe_dump({"policy": {**block, **settings}}, sort_keys=False)
    if not p.exists() or p.read_text() != text:
        p.write_text(text)
    return p


# Closed-loop settings of every demo policy (the comparisons behind them: bench/README.md §2.10).
# The policy is trained on the language window's last frame as goal (recipes/minicalvin/policy.yaml), so
# the goal is the plan's last frame: with oracle goals the subtask's final frame, with the planner its
# last generated frame (17 frames 4 steps apart, 5 of them the condition: 12 x 4 = 48 steps ahead).
DEMO_AGENT: dict[str, Any] = {
    "replan_every": 20,
    "condition_frames": 5,
    "goal_frames": 17,
    "goal_select": "final",
    "action_chunk": 1,
    # Deterministic DDPM sampling (SuSIE's CALVIN eval; Eq. 6 uses 1); the recorded 20-chain comparisons
    # do not separate 0 from 1 (bench/README.md §2.10).
    "temperature": 0.0,
    # Temporal ensembling (ACT, m = 0.1) of the overlapping chunk predictions: it lifts the long
    # budget's oracle-goal arm and costs no arm (bench/README.md §2.10).
    "ensemble": 0.1,
}

STATE_AGENT: dict[str, Any] = {"goals": "oracle"}  # no images: no goals are used

# Policies of the paper's Table 2/3 on the embedded benchmark: eval name: (policy settings, policy run).
TABLE_POLICIES = {
    "gevrm": ({}, GEVRM_POLICY),
    "oracle-goals": ({"goals": "oracle"}, "policy"),
    "no-sa": ({}, "policy_nosa"),
    "sa": ({}, "policy_sa"),  # trained only when the recipe fuses goals early (sa_ablation)
    "mlp": ({}, "policy_mlp"),
}
TABLE6_STEPS = (50, 40, 30, 20, 10)
TABLE7_CHUNKS = (1, 2, 3, 4)
SWEEP_ARM = "noise"  # the paper's Tables 6/7 are measured under random noise blocks, not on clean images


def sa_ablation(r: Path) -> list[tuple[str, str, list[str]]]:
    """(eval name, run, --set args) of the state-alignment comparison: the recipe's λ = 0 twin; when
    the recipe fuses goals early (one encoder, no ẑ to align), a two-encoder λ = 1 policy and its
    λ = 0 twin, trained from the same recipe otherwise."""
    model = read_recipe(r / "policy.yaml").get("model") or {}
    if model.get("goal_fusion", "late") == "early":
        late = ["--set", "model.goal_fusion=late"]
        return [("sa", "policy_sa", [*late, "--set", "model.sa_lambda=1"]),
                ("no-sa", "policy_nosa", [*late, "--set", "model.sa_lambda=0"])]  # fmt: skip
    return [("no-sa", "policy_nosa", ["--set", "model.sa_lambda=0"])]


def table_stages(cfg: DemoConfig, r: Path) -> list[Stage]:
    """Extra stages for the paper's tables: the state-alignment twins (``robustness``), with ``tables``
    also the MLP policy and the two sweeps; each ablation policy clean and under the five perturbations.

    The sweeps run on the noise-perturbed arm, as the paper's Tables 6 and 7 do."""
    seed = ["--seed", str(cfg.seed)]
    arms = "none" if cfg.quick else "all"
    both = min(2, cfg.workers)
    stages = []
    ablations = sa_ablation(r) + ([("mlp", "policy_mlp", ["--set", "model.kind=mlp"])] if cfg.tables else [])
    for _, run_name, sets in ablations:
        stages.append(
            Stage(
                f"train-{run_name.replace('_', '-')}",
                ["train", "policy", "--recipe", str(r / "policy.yaml"), "--data", "data/train.h5", "--out", run_name,
                 "--steps", str(cfg.policy_steps), *sets, *GOAL_RECON, *seed],  # twins of policy_gevrm
                [f"{run_name}/checkpoints/last"],
                resume_dir=run_name,
                after=("ingest", "train-vae"),
                inputs=(str(r / "policy.yaml"),),
            )
        )  # fmt: skip
    for name, run_name, _ in ablations:
        after = (f"train-{run_name.replace('_', '-')}", "train-planner")
        stages.append(_eval_stage(cfg, name, recipe_file(name), cfg.eval_scene, after, arms, cpus=both))
    if not cfg.tables:
        return stages
    sweep_arm = "none" if cfg.quick else SWEEP_ARM
    up = ("train-policy-gevrm", "train-planner")
    for name in [f"steps-{steps}" for steps in TABLE6_STEPS] + [f"chunk-{k}" for k in TABLE7_CHUNKS]:
        stages.append(_eval_stage(cfg, name, recipe_file(name), cfg.eval_scene, up, sweep_arm))
    return stages


def write_table_recipes(
    run_dir: Path, tables: bool = True, planner_settings: dict[str, Any] | None = None
) -> None:
    """The eval recipes of :func:`table_stages`: the Table 2/3 policies and, with ``tables``, the MLP
    policy and the Table 6/7 sweeps (without it, only what ``robustness`` evaluates)."""
    ps = planner_settings
    for name, (settings, policy) in TABLE_POLICIES.items():
        if tables or name != "mlp":
            write_eval_recipe(run_dir, name, policy, ps, **settings)
    if not tables:
        return
    for steps in TABLE6_STEPS:
        write_eval_recipe(run_dir, f"steps-{steps}", planner_settings=ps, planner_steps=steps)
    for k in TABLE7_CHUNKS:  # open-loop steps: each chunk's first k actions as predicted, not ensembled
        write_eval_recipe(run_dir, f"chunk-{k}", planner_settings=ps, action_chunk=k, ensemble=None)


def planner_settings(cfg: DemoConfig) -> dict[str, Any]:
    """Closed-loop settings of the planner-goal arms that the demo's configuration sets."""
    return {"cfg_scale": cfg.planner_cfg_scale} if cfg.planner_cfg_scale is not None else {}
