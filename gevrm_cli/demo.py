"""`gevrm demo`: the whole GEVRM pipeline on the embedded benchmark, as the commands a user runs.

Each stage is one `gevrm` command run in a child process (exactly what the report lists), with
its stdout in ``RUN/logs/<stage>.log`` and its progress bars on the terminal. A stage that
finished is recorded in ``RUN/stages/<stage>.json`` and skipped when the demo is run again or
resumed after a kill; its outputs are checked before skipping.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gevrm_cli.errors import GevrmError
from gevrm_cli.utils import write_json

log = logging.getLogger(__name__)


@dataclass
class Stage:
    name: str
    argv: list[str]
    """Arguments after `gevrm` (paths relative to the run folder are made absolute by the caller)."""
    outputs: list[str]
    """Paths (relative to the run folder) that must exist for the stage to count as done."""
    description: str = ""
    resume_dir: str | None = None
    """A training output folder: resumed when it has checkpoints/last, else started afresh."""


@dataclass
class StageResult:
    name: str
    command: str
    seconds: float
    status: str  # "done" | "reused" | "failed" | "interrupted"
    log: str
    returncode: int = 0


@dataclass
class DemoResult:
    run_dir: Path
    stages: list[StageResult] = field(default_factory=list)
    seconds: float = 0.0


class StageFailedError(GevrmError):
    def __init__(self, stage: str, log_path: Path, code: int, tail: str) -> None:
        super().__init__(f"{log_path}: demo stage {stage!r} failed (exit {code}); last lines: {tail}")


def command_line(stage: Stage) -> str:
    return "gevrm " + shlex.join(stage.argv)


def _done(run_dir: Path, stage: Stage) -> dict[str, Any] | None:
    marker = run_dir / "stages" / f"{stage.name}.json"
    if not marker.exists():
        return None
    rec = json.loads(marker.read_text())
    if rec.get("command") != command_line(stage):
        return None  # options changed: redo
    if not all((run_dir / o).exists() for o in stage.outputs):
        return None
    return rec


def run_stages(
    run_dir: Path,
    stages: list[Stage],
    on_stage: Callable[[Stage, str, float], None] | None = None,
    env: dict[str, str] | None = None,
    launcher: Sequence[str] | None = None,
) -> DemoResult:
    """Run (or reuse) each stage in order; stop at the first failure with its log tail.

    Each stage is a child process group that dies with the demo: SIGTERM, SIGHUP or SIGINT to
    the demo stops the running stage (and its workers) and raises StageInterruptedError; a
    SIGKILL of the demo reaches the stage through its parent-death signal. ``launcher`` is the
    command the stage arguments follow (default: this Python's ``-m gevrm_cli``).
    """
    from gevrm_cli.children import spawn_child

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "stages").mkdir(exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    prefix = list(launcher) if launcher is not None else [sys.executable, "-m", "gevrm_cli"]
    result = DemoResult(run_dir)
    t_all = time.perf_counter()
    with _stop_signals() as stop:
        for st in stages:
            stop.raise_if_stopped(run_dir, f"before stage {st.name!r}")
            log_path = run_dir / "logs" / f"{st.name}.log"
            cmd = command_line(st)
            rec = _done(run_dir, st)
            if rec is not None:
                result.stages.append(
                    StageResult(st.name, cmd, float(rec["seconds"]), "reused", str(log_path))
                )
                if on_stage:
                    on_stage(st, "reused", float(rec["seconds"]))
                continue
            if on_stage:
                on_stage(st, "start", 0.0)
            t0 = time.perf_counter()
            argv = list(st.argv)
            if st.resume_dir is not None:  # continue a killed training run, or start one
                argv.append(
                    "--resume"
                    if (run_dir / st.resume_dir / "checkpoints" / "last").exists()
                    else "--overwrite"
                )
            with open(log_path, "w") as logf:
                logf.write(f"$ gevrm {shlex.join(argv)}\n")
                logf.flush()
                proc = spawn_child(
                    [*prefix, *argv],
                    cwd=run_dir,
                    stdout=logf,
                    stderr=None,  # progress bars stay on the terminal
                    env={**os.environ, **(env or {})},
                )
                code = stop.wait(proc)
            dt = time.perf_counter() - t0
            if code != 0 and stop.signum is not None:
                result.stages.append(StageResult(st.name, cmd, dt, "interrupted", str(log_path), code))
                stop.raise_if_stopped(run_dir, f"during stage {st.name!r} (stage stopped)")
            if code != 0:
                tail = " | ".join(log_path.read_text().strip().splitlines()[-3:])
                result.stages.append(StageResult(st.name, cmd, dt, "failed", str(log_path), code))
                raise StageFailedError(st.name, log_path, code, tail)
            write_json(
                run_dir / "stages" / f"{st.name}.json", {"command": cmd, "seconds": dt, "outputs": st.outputs}
            )
            result.stages.append(StageResult(st.name, cmd, dt, "done", str(log_path)))
            if on_stage:
                on_stage(st, "done", dt)
        stop.raise_if_stopped(run_dir, "after the last stage")
    result.seconds = time.perf_counter() - t_all
    return result


class StageInterruptedError(GevrmError):
    def __init__(self, run_dir: Path, when: str, signum: int) -> None:
        self.signum = signum
        self.exit_code = 128 + signum  # what a shell reports for a process ended by that signal
        name = signal.Signals(signum).name
        super().__init__(f"{run_dir}: demo interrupted by {name} {when}; rerun the same command to resume")


class _StopSignals:
    """SIGTERM/SIGHUP/SIGINT to the demo: remembered here and passed on to the running stage's group."""

    STAGE_GRACE_S = 10.0

    def __init__(self) -> None:
        self.signum: int | None = None
        self._at = 0.0

    def handle(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum, self._at = signum, time.monotonic()

    def wait(self, proc: subprocess.Popen[bytes]) -> int:
        """Wait for the stage; once a stop signal came, stop its group (SIGKILL after the grace)."""
        from gevrm_cli.children import stop_group

        while True:
            try:
                return proc.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
            if self.signum is not None:
                # Python stages turn SIGINT into a clean "interrupted"; the rest get SIGTERM.
                sig = signal.SIGINT if self.signum == signal.SIGINT else signal.SIGTERM
                left = self.STAGE_GRACE_S - (time.monotonic() - self._at)
                return stop_group(proc, sig, grace_s=max(left, 0.5))

    def raise_if_stopped(self, run_dir: Path, when: str) -> None:
        if self.signum is not None:
            raise StageInterruptedError(run_dir, when, self.signum)


@contextlib.contextmanager
def _stop_signals() -> Iterator[_StopSignals]:
    stop = _StopSignals()
    if threading.current_thread() is not threading.main_thread():  # handlers live in the main thread
        yield stop
        return
    sigs = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)
    before = {s: signal.signal(s, stop.handle) for s in sigs}
    try:
        yield stop
    finally:
        for s, h in before.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- the demo's plan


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
    """Processes for collection and evaluation."""
    recipes: Path | None = None
    """Folder with vae.yaml, planner.yaml, policy.yaml, policy_state.yaml (default: recipes/minicalvin)."""
    train_scenes: str = "A"
    """Scenes the training chains are collected in."""
    chains_per_scene: int = 60
    """Expert chains (up to 5 subtasks each) collected per training scene."""
    heldout_episodes: int = 2
    """Scene-D play episodes for goal generation and metrics."""
    image_size: int = 64
    """Static camera side (px) for collection, training and evaluation."""
    vae_steps: int = 300
    planner_steps: int = 600
    policy_steps: int = 1500
    state_steps: int = 2000
    chains: int = 20
    """Evaluation chains per arm."""
    eval_scene: str = "A"
    """Scene of the main evaluation (a training scene: the targets of issue 11)."""
    heldout_scene: str | None = None
    """Also evaluate the oracle-goal and GEVRM policies here (long budget: D, never seen in training)."""
    ep_len: int = 360
    """Steps per subtask in evaluation (CALVIN: 360; --quick uses fewer, labelled in the report)."""
    generate_samples: int = 8
    tables: bool = False
    """Also run the ablations and sweeps of the paper's tables (recipes/minicalvin/README.md):
    no state alignment (λ = 0), the MLP policy, each under the five perturbations, planner sampling
    steps 50/40/30/20/10 (Table 6) and open-loop action steps 1–4 (Table 7) on the noise arm."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.budget not in ("default", "long"):
            raise GevrmError(f"--budget {self.budget!r}: expected default or long")
        if self.budget == "long":
            self.train_scenes, self.chains_per_scene, self.heldout_scene = "A,B,C", 100, "D"
            self.vae_steps, self.planner_steps, self.policy_steps, self.state_steps = 1000, 2000, 8000, 5000
            self.chains = 30
        if self.quick:
            self.chains_per_scene, self.heldout_episodes = 1, 1
            self.vae_steps, self.planner_steps, self.policy_steps, self.state_steps = 10, 10, 10, 10
            self.chains, self.ep_len, self.generate_samples = 1, 60, 2


def default_recipes() -> Path:
    here = Path(__file__).resolve().parents[1] / "recipes" / "minicalvin"
    if not (here / "policy.yaml").exists():
        raise GevrmError(f"{here}: recipes not found; run from a gevrm source checkout or pass --recipes DIR")
    return here


def _eval_stage(cfg: DemoConfig, name: str, policy: list[str], scene: str, perturb: str = "none",
                description: str = "", extra: list[str] | None = None) -> Stage:  # fmt: skip
    return Stage(
        f"eval-{name}",
        ["eval", *policy, "--chains", str(cfg.chains), "--scene", scene, "--static-size", str(cfg.image_size),
         "--gripper-size", "32", "--ep-len", str(cfg.ep_len), "--perturb", perturb, "--out", f"eval/{name}",
         "--workers", str(cfg.workers), "--seed", str(cfg.seed), *(extra or []), "--resume"],
        [f"eval/{name}/results.json"],
        description,
    )  # fmt: skip


def plan(cfg: DemoConfig) -> list[Stage]:
    """The commands of the demo, in order (paths relative to the run folder)."""
    r = (cfg.recipes or default_recipes()).resolve()
    px = str(cfg.image_size)
    cam = ["--static-size", px, "--gripper-size", "32"]
    seed = ["--seed", str(cfg.seed)]
    arms = "none" if cfg.quick else "all"

    def train(kind: str, name: str, recipe: str, steps: int, extra: list[str] | None = None) -> Stage:
        return Stage(
            f"train-{name.replace('_', '-')}",
            ["train", kind, "--recipe", str(r / recipe), "--data", "data/train.h5", *(extra or []),
             "--out", name, "--steps", str(steps), *seed],
            [f"{name}/checkpoints/last"],
            resume_dir=name,
        )  # fmt: skip

    stages = [
        Stage(
            "collect",
            ["collect", "--scenes", cfg.train_scenes, "--mode", "chains", "--episodes", str(cfg.chains_per_scene),
             "--tasks-per-episode", "5", "--out", "data/train", "--workers", str(cfg.workers), *cam, *seed,
             "--resume"],
            ["data/train/training/ep_start_end_ids.npy"],
            f"expert chains from CALVIN's start states on scenes {cfg.train_scenes}",
        ),
        Stage(
            "collect-heldout",
            ["collect", "--scenes", "D", "--episodes", str(cfg.heldout_episodes), "--split", "validation",
             "--out", "data/d", "--workers", str(cfg.workers), *cam, "--seed", str(cfg.seed + 1000), "--resume"],
            ["data/d/validation/ep_start_end_ids.npy"],
            "held-out expert play on scene D",
        ),
        Stage("ingest", ["ingest", "calvin", "data/train/training", "--out", "data/train.h5", "--overwrite"],
              ["data/train.h5"]),
        Stage("ingest-heldout", ["ingest", "calvin", "data/d/validation", "--out", "data/d.h5", "--overwrite"],
              ["data/d.h5"]),
        train("vae", "vae", "vae.yaml", cfg.vae_steps),
        train("planner", "planner", "planner.yaml", cfg.planner_steps, ["--vae", "vae"]),
        train("policy", "policy", "policy.yaml", cfg.policy_steps),
        train("policy", "policy_state", "policy_state.yaml", cfg.state_steps),
        Stage(
            "generate",
            ["generate", "--planner", "planner", "--data", "data/d.h5", "--out", "goals.h5", "--max-samples",
             str(cfg.generate_samples), *seed, "--overwrite"],
            ["goals.h5"],
            "goal videos for held-out scene-D episodes",
        ),
        Stage("metrics", ["metrics", "goals.h5", "--metrics", "ssim,psnr", "--out", "metrics.json", "--force"],
              ["metrics.json"]),
        _eval_stage(cfg, "expert", ["--policy", "expert"], cfg.eval_scene,
                    description="the scripted expert (upper bound)"),
        _eval_stage(cfg, "state", ["--policy", "gevrm", "--checkpoint", "state.yaml"], cfg.eval_scene,
                    description="privileged-state behaviour cloning (robot_obs + scene_obs + task): is the loop sound?"),
        _eval_stage(cfg, "oracle-goals", ["--policy", "gevrm", "--checkpoint", "oracle-goals.yaml"], cfg.eval_scene,
                    description="the visual policy with the subtask's final expert frame as goal (its upper bound)"),
        _eval_stage(cfg, "gevrm", ["--policy", "gevrm", "--checkpoint", "gevrm.yaml"], cfg.eval_scene,
                    arms if cfg.tables else "none",
                    "GEVRM closed loop (planner goals)" + (", clean and under each perturbation" if cfg.tables else ""),
                    ["--video", "videos", "--video-count", "1"]),
    ]  # fmt: skip
    if cfg.heldout_scene:
        for name in ("oracle-goals", "gevrm"):
            stages.append(
                _eval_stage(cfg, f"{name}-{cfg.heldout_scene.lower()}",
                            ["--policy", "gevrm", "--checkpoint", f"{name}.yaml"], cfg.heldout_scene,
                            description=f"{name} on held-out scene {cfg.heldout_scene}")
            )  # fmt: skip
    stages.append(
        Stage("viz", ["viz", "goals", "goals.h5", "--save", "goals.rrd"], ["goals.rrd"],
              "generated vs real goals in rerun")
    )  # fmt: skip
    return stages + (table_stages(cfg, r) if cfg.tables else [])


def write_gevrm_yaml(run_dir: Path, name: str = "gevrm", policy: str = "policy", **settings: Any) -> Path:
    """The closed-loop settings `gevrm eval --policy gevrm` reads (Algorithm 1, paper test hyperparameters)."""
    import yaml

    p = run_dir / f"{name}.yaml"
    body = {
        "checkpoint": str(run_dir / policy / "checkpoints" / "last"),
        "planner": str(run_dir / "planner" / "checkpoints" / "last"),
        "goals": "planner",
        **DEMO_AGENT,
        **settings,
    }
    p.write_text(yaml.safe_dump(body, sort_keys=False))
    return p


# Closed-loop settings of every demo policy (measured choices: README "Results on the embedded benchmark").
# The policy is trained on the language window's last frame as goal (recipes/minicalvin/policy.yaml), so
# the goal is the plan's last frame: with oracle goals the subtask's final frame, with the planner its
# last generated frame (17 frames, 4 steps apart: 48 steps ahead, about one subtask).
DEMO_AGENT: dict[str, Any] = {
    "replan_every": 20,
    "condition_frames": 5,
    "goal_frames": 17,
    "goal_select": "final",
    "action_chunk": 1,
    "temperature": 1.0,
}

# Policies of the paper's Table 2/3 on the embedded benchmark: (eval name, yaml settings, policy run).
TABLE_POLICIES = {
    "gevrm": ({}, "policy"),
    "oracle-goals": ({"goals": "oracle"}, "policy"),
    "no-sa": ({}, "policy_nosa"),
    "mlp": ({}, "policy_mlp"),
}
TABLE6_STEPS = (50, 40, 30, 20, 10)
TABLE7_CHUNKS = (1, 2, 3, 4)
SWEEP_ARM = "noise"  # the paper's Tables 6/7 are measured under random noise blocks, not on clean images


def table_stages(cfg: DemoConfig, r: Path) -> list[Stage]:
    """Extra stages for the paper's tables: ablation policies, their evals, and the two sweeps.

    The sweeps run on the noise-perturbed arm, as the paper's Tables 6 and 7 do."""
    seed = ["--seed", str(cfg.seed)]
    arms = "none" if cfg.quick else "all"
    stages = []
    for run_name, sets in (
        ("policy_nosa", ["--set", "model.sa_lambda=0"]),
        ("policy_mlp", ["--set", "model.kind=mlp"]),
    ):
        stages.append(
            Stage(
                f"train-{run_name.replace('_', '-')}",
                ["train", "policy", "--recipe", str(r / "policy.yaml"), "--data", "data/train.h5", "--out", run_name,
                 "--steps", str(cfg.policy_steps), *sets, *seed],
                [f"{run_name}/checkpoints/last"],
                resume_dir=run_name,
            )
        )  # fmt: skip
    for name in ("no-sa", "mlp"):
        stages.append(
            _eval_stage(
                cfg, name, ["--policy", "gevrm", "--checkpoint", f"{name}.yaml"], cfg.eval_scene, arms
            )
        )
    sweep_arm = "none" if cfg.quick else SWEEP_ARM
    for steps in TABLE6_STEPS:
        stages.append(_eval_stage(cfg, f"steps-{steps}", ["--policy", "gevrm", "--checkpoint", f"steps-{steps}.yaml"],
                                  cfg.eval_scene, sweep_arm))  # fmt: skip
    for k in TABLE7_CHUNKS:
        stages.append(_eval_stage(cfg, f"chunk-{k}", ["--policy", "gevrm", "--checkpoint", f"chunk-{k}.yaml"],
                                  cfg.eval_scene, sweep_arm))  # fmt: skip
    return stages


def write_table_yamls(run_dir: Path) -> None:
    for name, (settings, policy) in TABLE_POLICIES.items():
        write_gevrm_yaml(run_dir, name, policy, **settings)
    for steps in TABLE6_STEPS:
        write_gevrm_yaml(run_dir, f"steps-{steps}", planner_steps=steps)
    for k in TABLE7_CHUNKS:
        write_gevrm_yaml(run_dir, f"chunk-{k}", action_chunk=k)


# --------------------------------------------------------------------------- the report


def _load(p: Path) -> dict[str, Any] | None:
    return json.loads(p.read_text()) if p.exists() else None


def _fmt_ci(ci: list[float] | None) -> str:
    return f"{ci[0]:.2f}–{ci[1]:.2f}" if ci else ""


def eval_rows(name: str, res: dict[str, Any]) -> list[list[str]]:  # terminal summary
    """Rows in the paper's Table 2/3 layout: success for 1..5 chained instructions and avg. length."""
    rows = []
    for arm, a in res.get("arms", {}).items():
        sr = a.get("chain_sr", {})
        rows.append(
            [f"{name} ({arm})", str(a.get("n", ""))]
            + [f"{100 * sr.get(str(k), 0.0):.0f}%" for k in range(1, 6)]
            + [f"{a.get('avg_len', 0.0):.2f}", _fmt_ci(a.get("avg_len_ci95"))]
        )
    return rows


def _step_time(eval_dir: Path) -> float | None:
    """Wall seconds per control step over the clean arm's chains (policy + planner + sim)."""
    p = eval_dir / "chains.jsonl"
    if not p.exists():
        return None
    secs = steps = 0.0
    for line in p.read_text().splitlines():
        r = json.loads(line)
        if r.get("arm") == "clean":
            secs += float(r.get("elapsed_s", 0.0))
            steps += float(sum(r.get("steps", [])))
    return secs / steps if steps else None


def build_report(cfg: DemoConfig, result: DemoResult) -> dict[str, Any]:
    run = result.run_dir
    metrics = _load(run / "metrics.json")
    evals: dict[str, Any] = {}
    for d in sorted((run / "eval").glob("*")) if (run / "eval").exists() else []:
        res = _load(d / "results.json")
        if res:
            evals[d.name] = {
                "arms": res.get("arms", {}),
                "delta_vs_clean": res.get("delta_vs_clean"),
                "perturbed_average": res.get("perturbed_average"),
                "not_comparable_because": res.get("not_comparable_because"),
                "seconds_per_step": _step_time(d),
            }
    videos = (
        sorted(str(p.relative_to(run)) for p in (run / "videos").glob("*.mp4"))
        if (run / "videos").exists()
        else []
    )
    return {
        "quick": cfg.quick,
        "meaningful": not cfg.quick,
        "run_dir": str(run),
        "seconds": result.seconds,
        "stages": [s.__dict__ for s in result.stages],
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in cfg.__dict__.items()},
        "goal_metrics": (metrics or {}).get("metrics", {}),
        "eval": evals,
        "artifacts": {"rrd": "goals.rrd", "videos": videos, "report_md": "report.md"},
    }


_TABLE2 = (("expert", "scripted expert (upper bound)"), ("state", "privileged-state BC baseline"),
           ("gevrm", "GEVRM"), ("oracle-goals", "policy with oracle goals"),
           ("no-sa", "GEVRM without state alignment (λ = 0)"), ("mlp", "MLP policy"),
           ("oracle-goals-d", "policy with oracle goals, held-out scene D"),
           ("gevrm-d", "GEVRM, held-out scene D"))  # fmt: skip


def _row(label: str, a: dict[str, Any]) -> str:
    sr = a.get("chain_sr", {})
    cells = [label, str(a.get("n", ""))] + [f"{100 * sr.get(str(k), 0.0):.0f}%" for k in range(1, 6)]
    cells += [f"{a.get('avg_len', 0.0):.2f}", _fmt_ci(a.get("avg_len_ci95"))]
    return "| " + " | ".join(cells) + " |"


def report_markdown(rep: dict[str, Any]) -> str:
    ev = rep["eval"]
    lines = ["# gevrm demo report", ""]
    if rep["quick"]:
        lines += [
            "> **Smoke run (`--quick`)**: every stage ran on a tiny budget; the numbers below are not meaningful.",
            "",
        ]
    lines += [f"Run folder: `{rep['run_dir']}` — total {rep['seconds'] / 60:.1f} min.", ""]
    lines += ["## Goal generation (paper Table 1 layout; held-out scene D)", ""]
    gm = rep["goal_metrics"]
    if gm:
        lines += ["| metric | mean ± std | N |", "| --- | --- | --- |"]
        for k, v in gm.items():
            std = f" ± {v['std']:.3f}" if v.get("std") is not None else ""
            lines.append(f"| {k.upper()} | {v['mean']:.3f}{std} | {v.get('n', '')} |")
        lines += [
            "",
            "FID/FVD/LPIPS need pretrained weights (`gevrm doctor` lists them); SSIM/PSNR need none.",
            "",
        ]
    head = [
        "| policy | chains | 1 | 2 | 3 | 4 | 5 | avg. len | 95% CI |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    c = rep["config"]
    lines += [
        f"## Long-horizon success, clean (paper Table 2 layout; scene {c.get('eval_scene')} after training on "
        f"{c.get('train_scenes')})",
        "",
        *head,
    ]
    for key, label in _TABLE2:
        if key in ev and "clean" in ev[key]["arms"]:
            lines.append(_row(label, ev[key]["arms"]["clean"]))
    perturbed = [(k, e) for k, e in ev.items() if len(e["arms"]) > 1]
    if perturbed:
        lines += [
            "",
            "## Under perturbations (paper Table 3/8 layout: avg. len, Δ vs the paired clean arm)",
            "",
        ]
        arms = [a for a in next(iter(perturbed))[1]["arms"] if a != "clean"]
        lines += ["| policy | clean | " + " | ".join(arms) + " | average |", "| --- " * (len(arms) + 3) + "|"]
        for k, e in perturbed:
            cells = [dict(_TABLE2).get(k, k), f"{e['arms']['clean']['avg_len']:.2f}"]
            cells += [f"{e['arms'][a]['avg_len']:.2f}" for a in arms if a in e["arms"]]
            avg = e.get("perturbed_average") or {}
            cells.append(
                f"{avg.get('avg_len', float('nan')):.2f}"
                if isinstance(avg, dict) and "avg_len" in avg
                else ""
            )
            lines.append("| " + " | ".join(cells) + " |")
    sweeps = [("Planner sampling steps (paper Table 6 layout)", "steps-", "sampling steps"),
              ("Open-loop action steps (paper Table 7 layout)", "chunk-", "action steps")]  # fmt: skip
    for title, prefix, col in sweeps:
        rows = sorted(
            ((int(k[len(prefix) :]), e) for k, e in ev.items() if k.startswith(prefix)),
            key=lambda x: -x[0] if prefix == "steps-" else x[0],
        )
        if not rows:
            continue
        lines += [
            "",
            f"## {title}",
            "",
            f"| {col} | chains | avg. len ({SWEEP_ARM} arm) | 95% CI | s / control step |",
            "| --- | --- | --- | --- | --- |",
        ]
        for n, e in rows:
            a = e["arms"].get(SWEEP_ARM) or e["arms"].get("clean", {})  # the paper sweeps on the noise arm
            t = e.get("seconds_per_step")
            lines.append(
                f"| {n} | {a.get('n', '')} | {a.get('avg_len', 0.0):.2f} | {_fmt_ci(a.get('avg_len_ci95'))} | {t:.3f} |"
                if t
                else f"| {n} | {a.get('n', '')} | {a.get('avg_len', 0.0):.2f} | | |"
            )
        if prefix == "chunk-" and "mlp" in ev:
            t = ev["mlp"].get("seconds_per_step")
            a = ev["mlp"]["arms"].get(SWEEP_ARM) or ev["mlp"]["arms"].get("clean", {})
            lines.append(
                f"| MLP | {a.get('n', '')} | {a.get('avg_len', 0.0):.2f} | {_fmt_ci(a.get('avg_len_ci95'))} | {t:.3f} |"
                if t
                else ""
            )
    why = next(
        (e.get("not_comparable_because") for e in ev.values() if e.get("not_comparable_because")), None
    )
    if why:
        lines += [
            "",
            "Not comparable to published CALVIN numbers: "
            + "; ".join(why if isinstance(why, list) else [str(why)])
            + ".",
        ]
    lines += [
        "",
        "## Stages and the commands that produced them",
        "",
        "| stage | status | time | command |",
        "| --- | --- | --- | --- |",
    ]
    for s in rep["stages"]:
        lines.append(f"| {s['name']} | {s['status']} | {s['seconds']:.0f} s | `{s['command']}` |")
    lines += [
        "",
        "## Artefacts",
        "",
        f"- rerun recording: `{rep['artifacts']['rrd']}` (open with `rerun {rep['artifacts']['rrd']}`)",
    ]
    lines += [f"- rollout video: `{v}`" for v in rep["artifacts"]["videos"]]
    lines += ["- logs of every stage: `logs/`", ""]
    return "\n".join(lines)


def run_demo(cfg: DemoConfig, on_stage: Callable[[Stage, str, float], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the demo; write report.md and report.json in the run folder; return the report."""
    run = cfg.out.resolve()
    run.mkdir(parents=True, exist_ok=True)
    write_gevrm_yaml(run)
    write_gevrm_yaml(run, "oracle-goals", goals="oracle")
    write_gevrm_yaml(run, "state", "policy_state", goals="oracle")  # no images: no goals are used
    if cfg.tables:
        write_table_yamls(run)
    stages = plan(cfg)
    result = run_stages(run, stages, on_stage=on_stage)
    rep = build_report(cfg, result)
    write_json(run / "report.json", rep)
    from gevrm_cli.utils import atomic_path

    with atomic_path(run / "report.md") as tmp:
        tmp.write_text(report_markdown(rep))
    return rep
