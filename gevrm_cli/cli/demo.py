"""`gevrm demo`: the whole pipeline on the embedded benchmark, ending in one report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from gevrm_cli.cli.console import err, out
from gevrm_cli.cli.options import JsonOpt


def demo(
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Run folder (reused stages are not redone).")
    ] = Path("runs/demo"),
    quick: Annotated[
        bool, typer.Option("--quick", help="Smoke run in under 5 minutes (numbers not meaningful).")
    ] = False,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            "-j",
            min=1,
            help="CPU cores to keep busy: collect/eval workers and stages run at once.",
        ),
    ] = 2,
    recipes: Annotated[
        Path | None, typer.Option("--recipes", help="Folder with vae/planner/policy.yaml.")
    ] = None,
    budget: Annotated[
        str,
        typer.Option(
            "--budget",
            help="default (about 30 min on 2 cores: scene A) or long (about 2 h: scenes A, B, C and held-out D).",
        ),
    ] = "default",
    robustness: Annotated[
        bool,
        typer.Option(
            "--robustness",
            help="Also run GEVRM, the oracle-goal policy and the state-alignment twins under the five "
            "perturbations (paper Tables 3/8).",
        ),
    ] = False,
    tables: Annotated[
        bool,
        typer.Option(
            "--tables",
            help="Also run the ablations and sweeps of the paper's Tables 2, 3, 6, 7 (implies --robustness).",
        ),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Collect → ingest → train VAE, planner, policy → generate + metrics → eval (clean + 5 perturbations) → viz.

    Runs each stage as the `gevrm` command a user would type (listed in the report), several at
    once up to --workers cores, with its output in RUN/logs/<stage>.log. A finished stage is reused
    only while its command, training and eval recipes and upstream outputs are unchanged: edit a recipe
    and the stages that depend on it rerun. Rerun the same command to resume after an interruption. Ends with RUN/report.md, RUN/report.json, RUN/goals.rrd, RUN/videos/*.mp4.

    Examples:
        gevrm demo --quick --out runs/smoke
        gevrm demo --out runs/demo
        gevrm demo --budget long --out runs/demo-long   # scenes A, B, C; held-out D; about 2 h
        gevrm demo --robustness --out runs/demo       # + the five perturbations, GEVRM and its twins
        gevrm demo --tables --out runs/minicalvin     # the paper's tables on the embedded benchmark
    """
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from gevrm_cli.demo import DemoConfig, run_demo
    from gevrm_cli.locks import output_lock
    from gevrm_cli.utils import to_json_text

    cfg = DemoConfig(
        out=out_dir,
        quick=quick,
        budget=budget,
        workers=workers,
        recipes=recipes,
        robustness=robustness,
        tables=tables,
    )

    # One spinner line per running stage (several run at once; their own output is in RUN/logs/).
    live = Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=err)
    tasks: dict[str, int] = {}

    def on_stage(stage, status: str, seconds: float) -> None:
        if status == "start":
            tasks[stage.name] = live.add_task(f"[bold cyan]{stage.name}[/]  gevrm {' '.join(stage.argv[:2])}")
            return
        if stage.name in tasks:
            live.remove_task(tasks.pop(stage.name))
        if status == "reused":
            live.console.print(f"[dim]✓ {stage.name}: unchanged since its run ({seconds:.0f} s), reused[/]")
        else:
            live.console.print(f"[green]✓ {stage.name}[/] in {seconds:.0f} s  [dim]logs/{stage.name}.log[/]")

    with output_lock(out_dir):  # a second demo on the same folder is refused, not interleaved
        if as_json:
            rep = run_demo(cfg)
        else:
            with live:
                rep = run_demo(cfg, on_stage=on_stage)
    if as_json:
        print(to_json_text(rep))
        return
    from rich import box

    t = Table(
        title="gevrm demo" + (" (smoke run: numbers not meaningful)" if quick else ""),
        title_justify="left",
        box=box.SIMPLE_HEAD,
        padding=(0, 1),  # narrow: fits 80 columns with every cell on one line
    )
    from gevrm_cli.demo import eval_rows

    for col in ("policy", "n", "1", "2", "3", "4", "5", "avg.", "first (95% CI)"):
        t.add_column(col, no_wrap=True)

    for name, ev in rep["eval"].items():
        for row in eval_rows(name, ev):
            t.add_row(*row)
    out.print(t)
    gm = rep["goal_metrics"]
    if gm:
        out.print("goal metrics: " + ", ".join(f"{k.upper()} {v['mean']:.3f}" for k, v in gm.items()))
    out.print(f"report: {Path(rep['run_dir']) / 'report.md'}  ({rep['seconds'] / 60:.1f} min)")
