"""`gevrm eval`: closed-loop evaluation on the CALVIN protocol, clean and perturbed.

gevrm eval --policy expert --chains 10 --static-size 0
gevrm eval --policy random --chains 10 --perturb rotation --paired --out runs/eval_rot
gevrm eval --policy mypkg.policy:MyPolicy --checkpoint ckpt/ --perturb all --workers 2 --resume
gevrm eval --policy random --chains 10 --perturb rotation,rotation+noise --severity all --out runs/eval_sev
gevrm eval --policy ws://127.0.0.1:8000 --action-chunk 4 --chains 10
gevrm eval --recipe eval.yaml --envs-per-worker 8      # eval.yaml: policy: {name: gevrm, checkpoint: ..., goals: ...}
torchrun --nproc-per-node 2 --no-python gevrm eval --policy expert --chains 100 --static-size 0
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import c_stdout_to_stderr, err, out, progress
from gevrm_cli.cli.fieldhelp import field_help
from gevrm_cli.cli.options import JsonOpt, RecipeOpt, SetOpt
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.locks import output_lock


def _doc(name: str) -> str:
    """Option help = the EvalConfig field's docstring (written once, there)."""
    return field_help(EvalConfig, name)


# size: a Typer command: its 34 options, the --help examples and their mapping onto EvalConfig
def eval_cmd(
    policy: Annotated[Optional[str], typer.Option("--policy", "-p", help=_doc("policy"))] = None,
    checkpoint: Annotated[Optional[str], typer.Option("--checkpoint", help=_doc("checkpoint"))] = None,
    chains: Annotated[Optional[int], typer.Option("--chains", "-n", min=1, help=_doc("chains"))] = None,
    chain_ids: Annotated[
        Optional[str],
        typer.Option("--chain-ids", help=_doc("chain_ids")),
    ] = None,
    perturb: Annotated[
        Optional[str],
        typer.Option(
            "--perturb",
            help=_doc("perturb"),
        ),
    ] = None,
    severity: Annotated[
        Optional[str],
        typer.Option(
            "--severity",
            help=_doc("severity"),
        ),
    ] = None,
    perturb_cameras: Annotated[
        Optional[str],
        typer.Option(
            "--perturb-cameras", help="Which images are perturbed: static (default), gripper, both."
        ),
    ] = None,
    relative_to: Annotated[
        Optional[Path],
        typer.Option("--relative-to", help=_doc("relative_to")),
    ] = None,
    paired: Annotated[Optional[bool], typer.Option("--paired/--no-paired", help=_doc("paired"))] = None,
    env: Annotated[
        Optional[str],
        typer.Option(
            "--env",
            help=_doc("env"),
        ),
    ] = None,
    calvin_root: Annotated[
        Optional[Path],
        typer.Option(
            "--calvin-root",
            help=_doc("calvin_root"),
        ),
    ] = None,
    calvin_env_repo: Annotated[
        Optional[Path],
        typer.Option("--calvin-env-repo", help=_doc("calvin_env_repo")),
    ] = None,
    calvin_python: Annotated[
        Optional[Path],
        typer.Option("--calvin-python", help=_doc("calvin_python")),
    ] = None,
    scene: Annotated[Optional[str], typer.Option("--scene", help=_doc("scene"))] = None,
    renderer: Annotated[Optional[str], typer.Option("--renderer", help=_doc("renderer"))] = None,
    static_size: Annotated[Optional[int], typer.Option("--static-size", help=_doc("static_size"))] = None,
    gripper_size: Annotated[Optional[int], typer.Option("--gripper-size", help=_doc("gripper_size"))] = None,
    ep_len: Annotated[Optional[int], typer.Option("--ep-len", help=_doc("ep_len"))] = None,
    video: Annotated[Optional[Path], typer.Option("--video", help=_doc("video_dir"))] = None,
    video_count: Annotated[Optional[int], typer.Option("--video-count", help=_doc("video_count"))] = None,
    device: Annotated[Optional[str], typer.Option("--device", help=_doc("device"))] = None,
    action_chunk: Annotated[
        Optional[int],
        typer.Option("--action-chunk", min=1, help=_doc("action_chunk")),
    ] = None,
    out_dir: Annotated[Optional[Path], typer.Option("--out", "-o", help=_doc("out"))] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help=_doc("seed"))] = None,
    workers: Annotated[Optional[int], typer.Option("--workers", "-j", min=0, help=_doc("workers"))] = None,
    envs_per_worker: Annotated[
        Optional[int],
        typer.Option("--envs-per-worker", "-k", min=1, help=_doc("envs_per_worker")),
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help=_doc("resume"))] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=_doc("overwrite"))] = False,
    rerun: Annotated[
        bool,
        typer.Option(
            "--rerun", help="Stream rollouts to rerun (perturbed view, goal, actions, subtask events)."
        ),
    ] = False,
    rerun_save: Annotated[
        Optional[Path],
        typer.Option("--rerun-save", help="With --rerun: the .rrd file (default OUT/rollouts.rrd)."),
    ] = None,
    rerun_serve: Annotated[
        bool, typer.Option("--rerun-serve", help="With --rerun: serve on 127.0.0.1 instead.")
    ] = False,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Evaluate a policy closed-loop on CALVIN's 5-instruction chains, optionally under image perturbations.

    Writes OUT/chains.jsonl (one line per finished chain, so --resume continues a killed run),
    OUT/results.json and OUT/results.md (GEVRM Tab. 2/3 layout with 95 % intervals).

    Examples:
      gevrm eval --policy expert --chains 10 --static-size 0
      gevrm eval --policy random --chains 20 --perturb rotation --paired --workers 2
      gevrm eval --policy gevrm --checkpoint runs/policy/checkpoints/last --perturb all --resume
      gevrm eval --policy expert --chains 2 --perturb rotation --rerun       # writes OUT/rollouts.rrd
      gevrm eval --policy random --chains 20 --perturb rotation,rotation+noise --severity all \\
          --relative-to runs/eval_ref/results.json     # severity table, mCE, OUT/robustness.png
      gevrm eval --policy random --chains 20 --perturb scene,camera+noise --severity 2-4  # builtin env only
      gevrm eval --policy expert --chains 4 --perturb robot-init,instruction,object-swap --severity 1,3,5
      gevrm eval --policy expert --chains 10 --perturb profile   # every axis at 1, 3, 5: one table, one figure
      gevrm eval --env calvin --calvin-root task_D_D --calvin-python ~/calvin/.venv/bin/python --chain-ids 13,40-59
      gevrm eval --policy ws://127.0.0.1:8000 --action-chunk 4 --chains 10  # an openpi-protocol server
      gevrm eval --recipe eval.yaml --envs-per-worker 8  # policy: {name: gevrm, ...}; one batched forward per step
      gevrm eval --policy gevrm --checkpoint runs/policy/checkpoints/last --set policy.replan_every=10
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.evaluation.arms import CAMERAS
    from gevrm_cli.evaluation.config import policy_block
    from gevrm_cli.evaluation.runner import EvalConfig, run_eval

    if chain_ids is not None and chains is not None:
        raise ConfigError("--chain-ids", chain_ids, "names the chains itself: drop --chains")
    from gevrm_cli.utils import to_json_text

    cameras = None
    if perturb_cameras is not None:
        if perturb_cameras not in CAMERAS:
            raise ConfigError("--perturb-cameras", perturb_cameras, "expected static, gripper or both")
        cameras = CAMERAS[perturb_cameras]

    cfg = load_config(
        EvalConfig,
        recipe,
        overrides,
        normalize=policy_block,
        policy=policy,
        checkpoint=checkpoint,
        chains=chains,
        chain_ids=chain_ids,
        perturb=perturb,
        severity=severity,
        cameras=cameras,
        relative_to=relative_to,
        paired=paired,
        env=env,
        calvin_root=calvin_root,
        calvin_python=calvin_python,
        calvin_env_repo=calvin_env_repo,
        scene=scene,
        renderer=renderer,
        static_size=static_size,
        gripper_size=gripper_size,
        ep_len=ep_len,
        video_dir=video,
        video_count=video_count,
        device=device,
        action_chunk=action_chunk,
        out=out_dir,
        seed=seed,
        workers=workers,
        envs_per_worker=envs_per_worker,
        resume=resume or None,
        overwrite=overwrite or None,
    )
    rank0 = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 draws a bar
    if cfg.policy == "gevrm":
        from gevrm_cli.evaluation.policy_loader import agent_yaml_notice
        from gevrm_cli.policies.gevrm.factory import load_agent_config

        # a bad closed-loop setting fails here in one line, before the output folder or any worker
        load_agent_config(cfg.checkpoint, cfg.device, cfg.policy_options)
        notice = agent_yaml_notice(cfg.checkpoint)
        if notice and rank0:  # here, not in the policy loader: once per run, not per worker or env
            err.print(f"[yellow]warning:[/yellow] {notice}", highlight=False, soft_wrap=True)
    with contextlib.ExitStack() as stack:
        # Rank 0 locks the folder before --overwrite deletes or --resume reads anything; the other
        # ranks write only their own chains.rankN.jsonl.
        stack.enter_context(output_lock(cfg.out))
        observer = None
        if rerun:
            from gevrm_cli.viz.rollout import RolloutLogger
            from gevrm_cli.viz.sinks import SinkOptions, open_recording

            sinks = SinkOptions(
                save=None if rerun_serve else (rerun_save or Path(cfg.out) / "rollouts.rrd"),
                serve=rerun_serve,
            )
            Path(cfg.out).mkdir(parents=True, exist_ok=True)
            observer = RolloutLogger(
                stack.enter_context(open_recording("gevrm_eval", sinks, recording_name=f"eval {cfg.policy}"))
            )
        stack.enter_context(c_stdout_to_stderr())
        bar = stack.enter_context(progress("chain", enabled=not as_json and rank0))
        result = run_eval(cfg, progress=bar, observer=observer)
        if observer is not None and result.complete and "robustness" in result.report:
            from gevrm_cli.evaluation.robustness import CURVE_NAME, log_rerun

            log_rerun(observer.rec, result.report, Path(cfg.out) / CURVE_NAME)
    if not result.complete:
        err.print(
            f"rank {result.rank}/{result.world_size}: shard done ({result.ran} chains run); rank 0 writes results"
        )
        return
    if as_json:
        typer.echo(to_json_text(result.report))
        return
    render_summary(result.report)
    out.print(f"results: {result.results_json}  table: {result.results_md}")
    rob = result.report.get("robustness")
    if rob:
        line = f"robustness curve: {Path(cfg.out) / rob['curve']}"
        if rob["mean_relative_drop"] is not None:
            line += f"  mean relative drop {rob['mean_relative_drop']:.1%}"
        if rob.get("mCE") is not None:
            line += f"  mCE {rob['mCE']:.3f} (relative {rob['relative_mCE'] or float('nan'):.3f})"
        out.print(line)


def render_summary(report: dict) -> None:
    """The paper-style table on stdout (the same numbers as results.json)."""
    from rich.table import Table

    name = report["meta"]["policy"]["name"]
    t = Table(title=f"CALVIN chains ({report['meta']['chains']} chains, policy {name})", title_justify="left")
    deltas = any(report["delta_vs_clean"].values())
    # Fits 80 columns: arm keys instead of the paper's titles (results.md has those); errors are a warning line.
    cols = ["arm", "1", "2", "3", "4", "5", "avg len", "95% CI", *(["Δ clean"] if deltas else [])]
    for col in cols:
        t.add_column(col, justify="left" if col == "arm" else "right", no_wrap=True)
    for arm, s in report["arms"].items():
        lo, hi = s["avg_len_ci95"]
        d = report["delta_vs_clean"].get(arm)
        t.add_row(
            arm,
            *[f"{s['chain_sr'][i]:.2f}" for i in range(1, 6)],
            f"{s['avg_len']:.2f}",
            f"{lo:.2f}-{hi:.2f}",
            *([f"{d['avg_len_delta']:+.2f}" if d else ""] if deltas else []),
        )
    avg = report.get("perturbed_average")
    if avg:
        sr = [f"{avg['chain_sr'][i]:.2f}" for i in range(1, 6)]
        t.add_row("average", *sr, f"{avg['avg_len']:.2f}", "", *([""] if deltas else []))
    out.print(t)
    for w in report.get("warnings", []):
        out.print(f"[yellow]warning:[/yellow] {w}")
    if not report["comparable_to_published"]:
        out.print(
            "[yellow]not comparable to published numbers:[/yellow] "
            + "; ".join(report["not_comparable_because"])
        )
