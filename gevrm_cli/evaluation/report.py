"""Aggregate chain results the way CALVIN does, plus intervals, paired deltas and the paper's tables.

CALVIN (``utils.py::count_success``, docs/calvin.md §2.7): ``chain_sr[i] = #(completed >= i) / n``,
``avg_len = mean(completed)``, per task success/attempts where a task is attempted if it lies in
``seq[:completed]`` (solved) or is ``seq[completed]`` (the first failure). Added here: Wilson 95 %
intervals on every rate, a normal interval on avg. length, and for each perturbed arm the paired
difference to the clean arm over the same chains (docs/evaluation.md §2.2).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

Z95 = 1.959963984540054

ARM_TITLES = {
    "clean": "Clean",
    "shift": "Image Shift",
    "rotation": "Image Rotation",
    "color": "Color Jitter",
    "occlusion": "Image Occlusions",
    "noise": "Noise Interference",
}


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes out of n (0/0 gives (0, 1))."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_interval(x: np.ndarray, z: float = Z95) -> tuple[float, float]:
    """Normal-approximation interval of a mean (sample std, ddof=1); a single value gives (m, m)."""
    m = float(np.mean(x)) if len(x) else 0.0
    if len(x) < 2:
        return (m, m)
    half = z * float(np.std(x, ddof=1)) / math.sqrt(len(x))
    return (m - half, m + half)


def summarize_arm(records: list[dict[str, Any]]) -> dict[str, Any]:
    """CALVIN's numbers for one arm from its chain records (any order)."""
    records = sorted(records, key=lambda r: r["chain"])
    completed = np.array([r["completed"] for r in records], dtype=np.int64)
    n = len(records)
    chain_sr, chain_sr_ci = {}, {}
    for i in range(1, 6):
        k = int((completed >= i).sum())
        chain_sr[i] = k / n if n else 0.0
        chain_sr_ci[i] = wilson(k, n)
    task_info: dict[str, dict[str, int]] = {}
    for r in records:
        c = r["completed"]
        for j, t in enumerate(r["tasks"][: c + 1]):
            info = task_info.setdefault(t, {"success": 0, "total": 0})
            info["total"] += 1
            info["success"] += int(j < c)
    per_task = {
        t: {**v, "rate": v["success"] / v["total"], "ci95": wilson(v["success"], v["total"])}
        for t, v in sorted(task_info.items())
    }
    return {
        "n": n,
        "avg_len": float(completed.mean()) if n else 0.0,
        "avg_len_ci95": mean_interval(completed),
        "chain_sr": chain_sr,
        "chain_sr_ci95": chain_sr_ci,
        "task_info": per_task,
        "errors": sum(1 for r in records if r.get("error")),
        "error_examples": sorted({r["error"] for r in records if r.get("error")})[:5],
        "chains": [int(r["chain"]) for r in records],
    }


def paired_delta(arm: list[dict[str, Any]], control: list[dict[str, Any]]) -> dict[str, Any] | None:
    """avg. length of ``arm`` minus ``control`` over the chains both ran, with a paired interval."""
    a = {r["chain"]: r["completed"] for r in arm}
    b = {r["chain"]: r["completed"] for r in control}
    common = sorted(set(a) & set(b))
    if not common:
        return None
    d = np.array([a[c] - b[c] for c in common], dtype=np.float64)
    lo, hi = mean_interval(d)
    sr1 = float(np.mean([(a[c] >= 1) - (b[c] >= 1) for c in common]))
    return {
        "n_pairs": len(common),
        "avg_len_delta": float(d.mean()),
        "avg_len_delta_ci95": (lo, hi),
        "sr1_delta": sr1,
    }


def build_report(records: list[dict[str, Any]], arms: list[str], meta: dict[str, Any]) -> dict[str, Any]:
    """The results.json body: per-arm summaries, deltas vs clean, the average over perturbed arms."""
    by_arm = {a: [r for r in records if r["arm"] == a] for a in arms}
    summary = {a: summarize_arm(rs) for a, rs in by_arm.items()}
    perturbed = [a for a in arms if a != "clean"]
    deltas = {}
    if "clean" in by_arm:
        for a in perturbed:
            deltas[a] = paired_delta(by_arm[a], by_arm["clean"])
    average = None
    if len(perturbed) > 1:
        average = {
            "arms": perturbed,
            "avg_len": float(np.mean([summary[a]["avg_len"] for a in perturbed])),
            "chain_sr": {
                i: float(np.mean([summary[a]["chain_sr"][i] for a in perturbed])) for i in range(1, 6)
            },
        }
    n = min((s["n"] for s in summary.values()), default=0)
    reasons = []
    if n < 1000:
        reasons.append(f"{n} chains (the protocol uses 1000)")
    if meta.get("env", {}).get("env") != "calvin":
        reasons.append("builtin mimic env, not calvin_env")
    if meta.get("ep_len") != 360:
        reasons.append(f"ep_len={meta.get('ep_len')} (the protocol uses 360)")
    warnings = []
    if meta.get("env_consistent") is False:
        warnings.append("chains ran with different env/renderer settings (see env_info in chains.jsonl)")
    errors = sum(s["errors"] for s in summary.values())
    if errors:
        warnings.append(f"{errors} chains ended with an exception (counted as failures)")
    return {
        "format": "gevrm-eval",
        "warnings": warnings,
        "format_version": 1,
        "comparable_to_published": not reasons,
        "not_comparable_because": reasons,
        "arms": summary,
        "delta_vs_clean": deltas,
        "perturbed_average": average,
        # CALVIN's results.json layout (docs/calvin.md §2.7), one entry per arm instead of per epoch
        "calvin_results": {
            a: {
                "avg_seq_len": s["avg_len"],
                "chain_sr": s["chain_sr"],
                "task_info": {
                    t: {"success": v["success"], "total": v["total"]} for t, v in s["task_info"].items()
                },
            }
            for a, s in summary.items()
        },
        "meta": meta,
    }


def md_row(cells: list[str]) -> str:
    """One Markdown table row (shared by `gevrm eval` and `gevrm demo` reports)."""
    return "| " + " | ".join(cells) + " |"


def markdown(report: dict[str, Any]) -> str:
    """Paper-style tables (GEVRM Tab. 2 / Tab. 3 layout), intervals, deltas and per-task success."""
    policy = report["meta"].get("policy", {}).get("name", "policy")
    arms = report["arms"]
    lines = []
    if not report["comparable_to_published"]:
        lines += [
            "> **Not comparable to published CALVIN numbers:** "
            + "; ".join(report["not_comparable_because"])
            + ".",
            "",
        ]
    lines += [f"> Warning: {w}." for w in report.get("warnings", [])]
    if report.get("warnings"):
        lines.append("")
    lines += [
        md_row(["Perturbed Tasks", "Algorithms", "1", "2", "3", "4", "5", "Avg. Length"]),
        md_row(["---", "---", "---:", "---:", "---:", "---:", "---:", "---:"]),
    ]
    for a, s in arms.items():
        sr = [f"{s['chain_sr'][i]:.2f}" for i in range(1, 6)]
        lines.append(md_row([ARM_TITLES.get(a, a), policy, *sr, f"{s['avg_len']:.2f}"]))
    avg = report.get("perturbed_average")
    if avg:
        sr = [f"{avg['chain_sr'][i]:.2f}" for i in range(1, 6)]
        lines.append(md_row(["Average", policy, *sr, f"{avg['avg_len']:.2f}"]))
    lines += ["", "Wilson 95 % intervals (chain success) and normal 95 % interval (avg. length):", ""]
    lines += [
        md_row(["Arm", "n", "1", "5", "Avg. Length", "errors"]),
        md_row(["---", "---:", "---", "---", "---", "---:"]),
    ]
    for a, s in arms.items():
        ci1, ci5, cil = s["chain_sr_ci95"][1], s["chain_sr_ci95"][5], s["avg_len_ci95"]
        lines.append(
            md_row(
                [
                    ARM_TITLES.get(a, a),
                    str(s["n"]),
                    f"{s['chain_sr'][1]:.2f} [{ci1[0]:.2f}, {ci1[1]:.2f}]",
                    f"{s['chain_sr'][5]:.2f} [{ci5[0]:.2f}, {ci5[1]:.2f}]",
                    f"{s['avg_len']:.2f} [{cil[0]:.2f}, {cil[1]:.2f}]",
                    str(s["errors"]),
                ]
            )
        )
    deltas = {a: d for a, d in report.get("delta_vs_clean", {}).items() if d}
    if deltas:
        lines += ["", "Paired difference to the clean arm (same chains, same seeds):", ""]
        lines += [
            md_row(["Arm", "pairs", "Δ avg. length [95 %]", "Δ SR(1)"]),
            md_row(["---", "---:", "---", "---:"]),
        ]
        for a, d in deltas.items():
            lo, hi = d["avg_len_delta_ci95"]
            lines.append(
                md_row(
                    [
                        ARM_TITLES.get(a, a),
                        str(d["n_pairs"]),
                        f"{d['avg_len_delta']:+.2f} [{lo:+.2f}, {hi:+.2f}]",
                        f"{d['sr1_delta']:+.2f}",
                    ]
                )
            )
    tasks = sorted({t for s in arms.values() for t in s["task_info"]})
    if tasks:
        names = list(arms)
        lines += ["", "Per-task success (success / attempts):", ""]
        lines += [
            md_row(["Task", *[ARM_TITLES.get(a, a) for a in names]]),
            md_row(["---"] + ["---:"] * len(names)),
        ]
        for t in tasks:
            cells = []
            for a in names:
                v = arms[a]["task_info"].get(t)
                cells.append(f"{v['success']}/{v['total']}" if v else "–")
            lines.append(md_row([t, *cells]))
    from gevrm_cli.evaluation.robustness import markdown as robustness_markdown

    lines += robustness_markdown(report)
    return "\n".join(lines) + "\n"
