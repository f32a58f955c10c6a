"""Several ``--perturb profile`` runs side by side: one row per axis in LIBERO-Plus's order, one column
per policy, success@1 (first subtask) at each severity.

    side = side_by_side([load_reference(p) for p in paths], ["expert", "state", "visual"])
    print(side_by_side_markdown(side))

Each cell reads "s1 / s3 / s5" in percent. An axis a policy could not feel is "= clean" (its visual axes
when it reads no images, `evaluation.image_use`); a language-blind policy's instruction row is marked
"not language-conditioned" (`evaluation.language`). The clean row gives n and the Wilson interval, so the
resolution of every cell is on the page.
"""

from __future__ import annotations

from typing import Any

from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.evaluation.arms import PROFILE_GROUPS
from gevrm_cli.evaluation.report import wilson


def _profile(report: dict[str, Any], name: str) -> dict[str, Any]:
    prof = (report.get("robustness") or {}).get("profile")
    if prof is None:
        raise DatasetFormatError(report.get("_path", name), "not a --perturb profile run (no profile table)")
    return prof


def side_by_side(reports: list[dict[str, Any]], names: list[str]) -> dict[str, Any]:
    """The comparison as plain data (written as JSON beside the markdown)."""
    if len(reports) != len(names):
        raise ConfigError("--label", names, f"give one label per run ({len(reports)})")
    if len(set(names)) != len(names):
        raise ConfigError("--label", names, "labels must be unique")
    profiles = [_profile(r, n) for r, n in zip(reports, names)]
    levels = sorted({int(x) for p in profiles for x in p["levels"]})
    columns = []
    for rep, prof, name in zip(reports, profiles, names):
        clean = rep["arms"].get("clean") or {}
        n = int(clean.get("n", 0))
        k = round(float(prof["clean_success_1"] or 0.0) * n)
        rows = {r["axis"]: r for r in prof["rows"]}
        columns.append({
            "name": name, "path": rep.get("_path"), "policy": (rep.get("meta") or {}).get("policy"),
            "clean": {"n": n, "success_1": prof["clean_success_1"], "wilson95": list(wilson(k, n)),
                      "avg_len": prof["clean_avg_len"]},
            "rows": rows,
        })  # fmt: skip
    axes = [(g, a) for g, group in PROFILE_GROUPS for a in group if any(a in c["rows"] for c in columns)]
    table = []
    for group, axis in axes:
        cells = {}
        for c in columns:
            r = c["rows"].get(axis)
            if r is None:
                cells[c["name"]] = {"status": "absent"}
            elif r.get("not_run"):
                cells[c["name"]] = {"status": "same as clean", "why": r.get("excluded")}
            else:
                cells[c["name"]] = {
                    "status": "measured",
                    "graded": r["graded"],
                    "success_1": {str(k): v for k, v in r["success_1"].items()},
                    "excluded": r.get("excluded"),
                }
        table.append({"dimension": group, "axis": axis, "cells": cells})
    return {"levels": levels, "columns": [{k: v for k, v in c.items() if k != "rows"} for c in columns],
            "rows": table}  # fmt: skip


def _cell(cell: dict[str, Any], levels: list[int]) -> str:
    if cell["status"] == "absent":
        return "–"
    if cell["status"] == "same as clean":
        return "= clean"
    sr = cell["success_1"]
    if not cell["graded"]:
        text = f"{100 * next(iter(sr.values())):.0f}"
    else:
        text = " / ".join(f"{100 * sr[str(x)]:.0f}" if str(x) in sr else "–" for x in levels)
    return f"{text} ({cell['excluded']})" if cell.get("excluded") else text


def side_by_side_markdown(side: dict[str, Any]) -> str:
    """The comparison as a markdown table (success@1 in percent per severity)."""
    levels = side["levels"]
    names = [c["name"] for c in side["columns"]]
    sev = "/".join(str(x) for x in levels)
    lines = [
        f"Success on the first subtask (%), severity {sev} per cell; object-swap has one level.",
        "",
        "| dimension | axis | " + " | ".join(names) + " |",
        "|---|---|" + "---:|" * len(names),
    ]
    clean = []
    for c in side["columns"]:
        lo, hi = c["clean"]["wilson95"]
        clean.append(
            f"{100 * c['clean']['success_1']:.0f} (n = {c['clean']['n']}, {100 * lo:.0f}–{100 * hi:.0f})"
        )
    lines.append("| – | clean | " + " | ".join(clean) + " |")
    for row in side["rows"]:
        cells = [_cell(row["cells"][n], levels) for n in names]
        lines.append(f"| {row['dimension']} | {row['axis']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
