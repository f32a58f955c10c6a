"""`gevrm demo`: the whole GEVRM pipeline on the embedded benchmark, as the commands a user runs.

- ``plan``: the configuration and the stages (each one `gevrm` command, its upstream stages, cores);
- ``pipeline``: runs them as child processes, concurrently up to ``--workers`` cores, reusing a
  stage only when its command, input files and upstream outputs are unchanged;
- ``report``: report.json and report.md.
Each stage's output goes to ``RUN/logs/<stage>.log``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gevrm_cli.demo.pipeline import DemoResult, Stage, StageResult, run_stages
from gevrm_cli.demo.plan import (
    STATE_AGENT,
    TABLE6_STEPS,
    TABLE7_CHUNKS,
    DemoConfig,
    default_recipes,
    plan,
    planner_settings,
    table_stages,
    write_eval_recipe,
    write_table_recipes,
)
from gevrm_cli.demo.report import build_report, eval_rows, report_markdown
from gevrm_cli.utils import write_json

__all__ = [
    "TABLE6_STEPS",
    "TABLE7_CHUNKS",
    "DemoConfig",
    "DemoResult",
    "Stage",
    "StageResult",
    "default_recipes",
    "eval_rows",
    "plan",
    "run_demo",
    "run_stages",
    "table_stages",
]


def run_demo(cfg: DemoConfig, on_stage: Callable[[Stage, str, float], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the demo; write report.md and report.json in the run folder; return the report."""
    from gevrm_cli.utils import atomic_path

    run = cfg.out.resolve()
    run.mkdir(parents=True, exist_ok=True)
    ps = planner_settings(cfg)
    write_eval_recipe(run, planner_settings=ps)
    write_eval_recipe(run, "oracle-goals", goals="oracle")
    write_eval_recipe(run, "state", "policy_state", **STATE_AGENT)
    if cfg.robustness:
        write_table_recipes(run, tables=cfg.tables, planner_settings=ps)
    result = run_stages(run, plan(cfg), on_stage=on_stage, cpus=cfg.workers)
    rep = build_report(cfg, result)
    write_json(run / "report.json", rep)
    with atomic_path(run / "report.md") as tmp:
        tmp.write_text(report_markdown(rep))
    return rep
