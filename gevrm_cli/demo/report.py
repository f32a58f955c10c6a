"""The demo's report: report.json (everything measured, with the commands) and report.md, whose
tables use the paper's layouts and the same row format as `gevrm eval`'s own report."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gevrm_cli.demo.pipeline import DemoResult
from gevrm_cli.demo.plan import GOAL_QUALITY, SWEEP_ARM, DemoConfig
from gevrm_cli.evaluation.report import md_row

POLICY_COLUMNS = (
    "policy",
    "chains",
    "1",
    "2",
    "3",
    "4",
    "5",
    "avg. len (95% CI)",
    "first subtask (Wilson 95%)",
)


def _load(p: Path) -> dict[str, Any] | None:
    return json.loads(p.read_text()) if p.exists() else None


def _fmt_ci(ci: list[float] | None) -> str:
    return f"{ci[0]:.2f}–{ci[1]:.2f}" if ci else ""


def _policy_cells(label: str, a: dict[str, Any], avg_ci: bool = True) -> list[str]:
    """One policy in the paper's Table 2/3 layout: success for 1..5 chained instructions, avg. length
    (with its interval unless ``avg_ci`` is False), first-subtask success with its Wilson interval."""
    sr, n = a.get("chain_sr", {}), int(a.get("n", 0))
    cells = [label, str(n)] + [f"{100 * sr.get(str(k), 0.0):.0f}%" for k in range(1, 6)]
    ci = a.get("avg_len_ci95") if avg_ci else None
    cells.append(f"{a.get('avg_len', 0.0):.2f}" + (f" ({max(ci[0], 0.0):.2f}–{ci[1]:.2f})" if ci else ""))
    ci1 = (a.get("chain_sr_ci95") or {}).get("1")
    first = f"{round(sr.get('1', 0.0) * n)}/{n}"
    cells.append(first + (f" ({100 * ci1[0]:.0f}–{100 * ci1[1]:.0f}%)" if ci1 else ""))
    return cells


def eval_rows(name: str, res: dict[str, Any]) -> list[list[str]]:  # terminal summary
    """Rows of the terminal summary, one per arm of one evaluation: report.md's cells without the
    avg.-length interval (80 columns); the arm is named only when there are several."""
    arms = res.get("arms", {})
    return [
        _policy_cells(name if list(arms) == ["clean"] else f"{name} ({arm})", a, avg_ci=False)
        for arm, a in arms.items()
    ]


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


def _goal_quality(run: Path, heldout_plan: dict[str, Any] | None) -> dict[str, Any]:
    """SSIM/PSNR of the VAE's reconstructions and the planner's predictions, training vs held-out."""
    out: dict[str, Any] = {}
    for key, (file, _, _) in GOAL_QUALITY.items():
        m = _load(run / f"metrics_{file.removesuffix('.h5')}.json")
        if m:
            out[key] = m.get("metrics", {})
    if heldout_plan:
        out["planner-heldout"] = heldout_plan.get("metrics", {})
    return out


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
        "goal_quality": _goal_quality(run, metrics),
        "eval": evals,
        "artifacts": {"rrd": "goals.rrd", "videos": videos, "report_md": "report.md"},
    }


_TABLE2 = (("expert", "scripted expert (upper bound)"), ("state", "privileged-state BC baseline"),
           ("gevrm", "GEVRM"), ("oracle-goals", "policy with oracle goals"),
           ("sa", "two encoders with state alignment (λ = 1)"),
           ("no-sa", "no state alignment (λ = 0, two encoders)"), ("mlp", "MLP policy"),
           ("oracle-goals-d", "policy with oracle goals, held-out scene D"),
           ("gevrm-d", "GEVRM, held-out scene D"))  # fmt: skip


def _row(label: str, a: dict[str, Any]) -> str:
    return md_row(_policy_cells(label, a))


def _goal_quality_lines(gq: dict[str, Any]) -> list[str]:
    if not gq:
        return []

    def cell(key: str, metric: str) -> str:
        v = gq.get(key, {}).get(metric)
        return f"{v['mean']:.3f}" if v and v.get("mean") is not None else "–"

    lines = [
        "### Goal quality by source: the VAE's reconstruction bounds what the planner can show",
        "",
        "| goals | SSIM train scene | SSIM held-out D | PSNR train scene | PSNR held-out D |",
        "| --- | --- | --- | --- | --- |",
    ]
    rows = (("vae", "VAE reconstruction (encode → decode)"), ("planner", "planner prediction"),
            ("copy", "last condition frame repeated (no motion)"))  # fmt: skip
    for src, label in rows:
        lines.append(
            f"| {label} | {cell(src + '-train', 'ssim')} | {cell(src + '-heldout', 'ssim')} | "
            f"{cell(src + '-train', 'psnr')} | {cell(src + '-heldout', 'psnr')} |"
        )
    return [*lines, ""]


def _paired_delta_lines(perturbed: list[tuple[str, dict[str, Any]]], arms: list[str]) -> list[str]:
    """Each perturbed arm's avg. length minus its clean arm's over the same chains, with the paired 95 %
    interval (`gevrm eval`'s ``delta_vs_clean``): an interval that excludes 0 is a measured loss."""
    rows = []
    for k, e in perturbed:
        d = e.get("delta_vs_clean") or {}
        if not d:
            continue
        cells = []
        for a in arms:
            x = d.get(a)
            cells.append(
                f"{x['avg_len_delta']:+.2f} ({x['avg_len_delta_ci95'][0]:+.2f}, {x['avg_len_delta_ci95'][1]:+.2f})"
                if x and x.get("avg_len_delta_ci95")
                else ""
            )
        rows.append(f"| {dict(_TABLE2).get(k, k)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "",
        "Paired Δ avg. length against the clean arm on the same chains (95 % interval):",
        "",
        "| policy | " + " | ".join(arms) + " |",
        "| --- " * (len(arms) + 1) + "|",
        *rows,
    ]


def _time_line(rep: dict[str, Any]) -> str:
    """This invocation's wall time, and, when it reused stages, what the stages took when they ran:
    a rerun that reuses most of a run says so instead of passing off its own minutes as the run's."""
    here = f"this invocation {rep['seconds'] / 60:.1f} min"
    stages = rep.get("stages") or []
    reused = [s for s in stages if s.get("status") == "reused"]
    if not reused:
        return here
    own = sum(float(s.get("seconds", 0.0)) for s in stages) / 60
    return (
        f"{here} ({len(reused)} of {len(stages)} stages reused); the stages' own times add up to "
        f"{own:.1f} min (up to --workers ran at once)"
    )


def report_markdown(rep: dict[str, Any]) -> str:
    ev = rep["eval"]
    lines = ["# gevrm demo report", ""]
    if rep["quick"]:
        lines += [
            "> **Smoke run (`--quick`)**: every stage ran on a tiny budget; the numbers below are not meaningful.",
            "",
        ]
    lines += [f"Run folder: `{rep['run_dir']}` — {_time_line(rep)}.", ""]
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
    lines += _goal_quality_lines(rep.get("goal_quality") or {})
    head = [md_row(list(POLICY_COLUMNS)), md_row(["---"] * len(POLICY_COLUMNS))]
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
        lines += _paired_delta_lines(perturbed, arms)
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
        status = f"{s['status']} ({s['reason']})" if s.get("reason") else s["status"]
        lines.append(f"| {s['name']} | {status} | {s['seconds']:.0f} s | `{s['command']}` |")
    lines += [
        "",
        "## Artefacts",
        "",
        f"- rerun recording: `{rep['artifacts']['rrd']}` (open with `rerun {rep['artifacts']['rrd']}`)",
    ]
    lines += [f"- rollout video: `{v}`" for v in rep["artifacts"]["videos"]]
    lines += ["- logs of every stage: `logs/`", ""]
    return "\n".join(lines)
