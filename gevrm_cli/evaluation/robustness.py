"""Robustness summary of an evaluation: perturbation × severity table, summary scores, curve figure.

For every perturbed arm (grouped by its perturbation, one row per severity): avg. length and
success@1..5 with their 95 % intervals (from `report.summarize_arm`), the paired delta against the
clean arm, and the relative drop ``(clean - arm) / clean`` of the avg. length. Summary scores:

* mean relative drop: the mean of the arms' relative drops (0 = unaffected, 1 = nothing solved);
* corruption error, ImageNet-C style (Hendrycks & Dietterich 2019): with the error of an arm
  ``E = 1 - avg_len / 5`` (the share of the five instructions not completed),
  ``CE_p = Σ_s E_{p,s} / Σ_s E^ref_{p,s}`` over the severities both runs have, against a reference run
  (``--relative-to OTHER/results.json``); ``mCE`` is the mean over perturbations, and the relative
  versions subtract each run's clean error first (``Σ_s (E_{p,s} - E_clean) / Σ_s (E^ref_{p,s} - E^ref_clean)``).
  CE < 1 means more robust than the reference.

``robustness.png`` next to results.md draws success@1 (with Wilson intervals) and avg. length against
severity, one line per perturbation; severity 0 is the clean arm, the paper's setting a separate point
(where an ungraded axis, object-swap, sits too), and the legend names every colour.

The instruction rows of a policy that takes no language (`evaluation.language.language_use`) are
reported as "not language-conditioned" and left out of the mean relative drop and the CEs: a flat
curve there says nothing about robustness. ``--perturb profile`` adds ``profile``: one row per axis in
LIBERO-Plus's order of dimensions (`arms.PROFILE_GROUPS`), avg. length per level next to clean; the
visual axes of a policy that reads no images (`evaluation.image_use`) are not run and read "= clean".
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.evaluation import probes
from gevrm_cli.evaluation.arms import PROFILE, PROFILE_GROUPS, UNGRADED, parse_arm
from gevrm_cli.perturb import PAPER

CURVE_NAME = "robustness.png"
ERROR_DEFINITION = "1 - avg_len / 5"


def error_of(avg_len: float) -> float:
    return 1.0 - float(avg_len) / 5.0


def load_reference(path: str | Path, needed_by: str = "--relative-to") -> dict[str, Any]:
    """A run's results.json (a folder means its results.json): the reference of ``--relative-to``, or
    the runs ``needed_by`` names; one-line errors for anything else."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetFormatError(path, f"not found ({needed_by} needs a gevrm eval results.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetFormatError(path, f"not a readable JSON file ({type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != "gevrm-eval" or "arms" not in data:
        raise DatasetFormatError(path, "not a gevrm eval results.json (format != gevrm-eval)")
    data["_path"] = str(path)
    return data


def excluded(report: dict[str, Any], base: str) -> str | None:
    """Why the rows of ``base`` stay out of the summary scores (None: they count)."""
    lang = report.get("language") or {}
    if "instruction" in base.split("+") and lang.get("language_conditioned") is False:
        return "not language-conditioned"
    return None


def table(report: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{perturbation: {severity: row}}`` for every perturbed arm of a report, in report order."""
    arms = report["arms"]
    clean = arms.get("clean")
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name, s in arms.items():
        if name == "clean":
            continue
        arm = parse_arm(name)
        drop = None
        if clean is not None and clean["avg_len"] > 0:
            drop = (clean["avg_len"] - s["avg_len"]) / clean["avg_len"]
        out.setdefault(arm.base, {})[str(arm.severity)] = {
            "arm": name,
            "n": s["n"],
            "avg_len": s["avg_len"],
            "avg_len_ci95": s["avg_len_ci95"],
            "success": s["chain_sr"],
            "success_ci95": s["chain_sr_ci95"],
            "delta_vs_clean": (report.get("delta_vs_clean") or {}).get(name),
            "relative_drop": drop,
            "error": error_of(s["avg_len"]),
            "graded": not set(arm.components) <= set(UNGRADED),
            "excluded": excluded(report, arm.base),
        }
    return out


def _ce(rows: dict[str, Any], ref_rows: dict[str, Any], clean: float | None, ref_clean: float | None) -> Any:
    common = [s for s in rows if s in ref_rows]
    if not common:
        return None, None, []
    num = sum(rows[s]["error"] for s in common)
    den = sum(ref_rows[s]["error"] for s in common)
    ce = num / den if den > 0 else None
    rel = None
    if clean is not None and ref_clean is not None:
        rnum = sum(rows[s]["error"] - clean for s in common)
        rden = sum(ref_rows[s]["error"] - ref_clean for s in common)
        rel = rnum / rden if rden > 0 else None
    return ce, rel, common


def summarize(report: dict[str, Any], reference: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``robustness`` section of results.json (see the module docstring)."""
    rows = table(report)
    arms = report["arms"]
    clean = arms.get("clean")
    drops = [
        r["relative_drop"]
        for per in rows.values()
        for r in per.values()
        if r["relative_drop"] is not None and not r["excluded"]
    ]
    out: dict[str, Any] = {
        "clean_avg_len": clean["avg_len"] if clean else None,
        "table": rows,
        "mean_relative_drop": float(np.mean(drops)) if drops else None,
        "error_definition": ERROR_DEFINITION,
        "curve": CURVE_NAME,
    }
    if (report.get("meta") or {}).get("config", {}).get("perturb") == PROFILE:
        out["profile"] = profile(report, rows)
    if reference is None:
        return out
    ref_rows = table(reference)
    c_err = error_of(clean["avg_len"]) if clean else None
    ref_clean = reference["arms"].get("clean")
    rc_err = error_of(ref_clean["avg_len"]) if ref_clean else None
    ce, rel, matched = {}, {}, {}
    for base, per in rows.items():
        if base not in ref_rows or excluded(report, base):
            continue
        ce[base], rel[base], matched[base] = _ce(per, ref_rows[base], c_err, rc_err)
    ces = [v for v in ce.values() if v is not None]
    rels = [v for v in rel.values() if v is not None]
    out["reference"] = {
        "path": reference.get("_path"),
        "policy": (reference.get("meta") or {}).get("policy"),
        "clean_avg_len": ref_clean["avg_len"] if ref_clean else None,
        "matched_severities": matched,
    }
    out["corruption_error"] = ce
    out["mCE"] = float(np.mean(ces)) if ces else None
    out["relative_corruption_error"] = rel
    out["relative_mCE"] = float(np.mean(rels)) if rels else None
    if not ce:
        out["reference"]["warning"] = "no perturbation of this run is in the reference run"
    return out


def profile(report: dict[str, Any], rows: dict[str, dict[str, dict[str, Any]]]) -> dict[str, Any]:
    """``--perturb profile``'s table: per axis (LIBERO-Plus order) avg. length and success@1 per level."""
    clean = report["arms"].get("clean")
    levels = sorted({int(s) for per in rows.values() for s in per if s != PAPER})
    out = []
    skipped = {parse_arm(a).base for a in report.get("skipped_arms") or {}}
    for group, axes in PROFILE_GROUPS:
        for axis in axes:
            per = rows.get(axis)
            if per is None and axis in skipped and clean is not None:  # image-blind policy: = clean
                out.append({
                    "dimension": group, "axis": axis, "graded": True, "not_run": True,
                    "avg_len": {}, "success_1": {}, "mean_relative_drop": None,
                    "excluded": "reads no images",
                })  # fmt: skip
                continue
            if per is None:
                continue
            drops = [r["relative_drop"] for r in per.values() if r["relative_drop"] is not None]
            out.append({
                "dimension": group, "axis": axis, "graded": next(iter(per.values()))["graded"],
                "avg_len": {s: r["avg_len"] for s, r in per.items()},
                "success_1": {s: r["success"][1] for s, r in per.items()},
                "mean_relative_drop": float(np.mean(drops)) if drops else None,
                "excluded": next(iter(per.values()))["excluded"],
            })  # fmt: skip
    return {
        "levels": levels,
        "clean_avg_len": clean["avg_len"] if clean else None,
        "clean_success_1": clean["chain_sr"][1] if clean else None,
        "order": "LIBERO-Plus's dimensions: " + ", ".join(g for g, _ in PROFILE_GROUPS),
        "rows": out,
    }


def attach(
    report: dict[str, Any], reference: dict[str, Any] | None, reference_path: Any, out: Path | None
) -> None:
    """Add ``report["robustness"]`` and draw the curve into ``out`` when the run has perturbed arms."""
    if not any(a != "clean" for a in report["arms"]):
        return
    report["robustness"] = summarize(report, reference)
    if out is not None:
        write_curve(report, Path(out) / CURVE_NAME)


# ----------------------------------------------------------------------------------------- markdown


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "–" if v is None else format(v, spec)


def markdown(report: dict[str, Any]) -> list[str]:
    """results.md lines of the robustness section (empty without one)."""
    rob = report.get("robustness")
    if not rob:
        return []
    lines = ["", "Robustness per perturbation and severity (levels: gevrm_cli.perturb; 0 = clean):", ""]
    head = [
        "Perturbation",
        "Severity",
        "n",
        "Avg. Length [95 %]",
        "1",
        "2",
        "3",
        "4",
        "5",
        "Δ clean",
        "rel. drop",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * 9) + "|"]
    for base, per in rob["table"].items():
        for sev, r in per.items():
            lo, hi = r["avg_len_ci95"]
            sr = [f"{r['success'][i]:.2f}" for i in range(1, 6)]
            d = r["delta_vs_clean"]
            drop = r.get("excluded") or _fmt(r["relative_drop"], ".1%")
            cells = [base, sev if r.get("graded", True) else "one level", str(r["n"]),
                     f"{r['avg_len']:.2f} [{lo:.2f}, {hi:.2f}]", *sr,
                     f"{d['avg_len_delta']:+.2f}" if d else "–", drop]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Mean relative drop of avg. length vs clean: {_fmt(rob['mean_relative_drop'], '.1%')}."]
    skipped = report.get("skipped_arms") or {}
    if skipped:
        lines += ["", f"Not run ({next(iter(skipped.values()))}): {', '.join(skipped)}."]
    if "profile" in rob:
        lines += profile_markdown(rob["profile"], rob.get("corruption_error"))
    lines += probes.markdown(report)
    if "corruption_error" in rob:
        ref = rob["reference"]
        lines += [
            "",
            f"Corruption error vs {ref['path']} (E = {rob['error_definition']}; < 1 = more robust): "
            f"mCE {_fmt(rob['mCE'], '.3f')}, relative mCE {_fmt(rob['relative_mCE'], '.3f')}.",
            "",
            "| Perturbation | CE | relative CE | severities |",
            "|---|---:|---:|---|",
        ]
        for base, ce in rob["corruption_error"].items():
            rel = rob["relative_corruption_error"].get(base)
            sevs = ", ".join(ref["matched_severities"].get(base, []))
            lines.append(f"| {base} | {_fmt(ce, '.3f')} | {_fmt(rel, '.3f')} | {sevs} |")
        if ref.get("warning"):
            lines.append(f"\n> Warning: {ref['warning']}.")
    lines += ["", f"![robustness curve]({rob['curve']})"]
    return lines


def profile_markdown(prof: dict[str, Any], ce: dict[str, Any] | None) -> list[str]:
    levels = [str(x) for x in prof["levels"]]
    head = ["Dimension", "Axis", "clean", *[f"severity {x}" for x in levels], "mean rel. drop"]
    head += ["CE"] if ce is not None else []
    lines = ["", f"Robustness profile: avg. length (success@1) per severity; {prof['order']}.", ""]
    lines += ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    clean = f"{_fmt(prof['clean_avg_len'])} ({_fmt(prof['clean_success_1'])})"
    for r in prof["rows"]:
        if r.get("not_run"):
            cells = ["= clean (not run)"] * len(levels)
        elif r["graded"]:
            cells = [
                f"{r['avg_len'][x]:.2f} ({r['success_1'][x]:.2f})" if x in r["avg_len"] else "–"
                for x in levels
            ]
        else:  # one setting: under every level
            v = next(iter(r["avg_len"]))
            cells = [f"{r['avg_len'][v]:.2f} ({r['success_1'][v]:.2f}), one level"] + [""] * (len(levels) - 1)
        row = [
            r["dimension"],
            r["axis"],
            clean,
            *cells,
            r["excluded"] or _fmt(r["mean_relative_drop"], ".1%"),
        ]
        row += [_fmt(ce.get(r["axis"]), ".3f")] if ce is not None else []
        lines.append("| " + " | ".join(row) + " |")
    return lines


# ----------------------------------------------------------------------------------------- figure

# tab10, then darker/lighter shades, so a profile's 13 axes all get their own colour
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
            (0, 0, 128), (128, 0, 0), (0, 100, 0), (255, 215, 0), (0, 0, 0), (255, 105, 180)]  # fmt: skip


def curve_points(report: dict[str, Any]) -> dict[str, list[tuple[Any, float, float, float, float]]]:
    """Per perturbation: (x, success@1, lo, hi, avg_len) with x = 0 (clean), 1-5 or "paper"."""
    arms = report["arms"]
    clean = arms.get("clean")
    out: dict[str, list[tuple[Any, float, float, float, float]]] = {}
    for base, per in table(report).items():
        pts: list[tuple[Any, float, float, float, float]] = []
        if clean is not None and any(s != PAPER for s in per):
            lo, hi = clean["chain_sr_ci95"][1]
            pts.append((0, clean["chain_sr"][1], lo, hi, clean["avg_len"]))
        for sev, r in per.items():
            lo, hi = r["success_ci95"][1]
            pts.append((sev if sev == PAPER else int(sev), r["success"][1], lo, hi, r["avg_len"]))
        out[base] = pts
    return out


def render_curve(report: dict[str, Any], width: int = 960, height: int = 420) -> np.ndarray:
    """The robustness figure as an RGB uint8 image (drawn with OpenCV: no plotting dependency)."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    pts = curve_points(report)
    has_paper = any(p[0] == PAPER for ps in pts.values() for p in ps)
    graded = {b: not set(b.split("+")) <= set(UNGRADED) for b in pts}
    graded_paper = any(graded[b] and any(p[0] == PAPER for p in ps) for b, ps in pts.items())
    paper_label = "paper" if graded_paper else "1 level"
    xs = [0, 1, 2, 3, 4, 5] + ([6] if has_paper else [])
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    legend_w = 190
    panel_w = (width - legend_w) // 2
    panels = [("success@1 (Wilson 95 %)", 1.0, 1), ("avg. length", 5.0, 4)]
    for k, (title, ymax, key) in enumerate(panels):
        x0, x1 = k * panel_w + 55, (k + 1) * panel_w - 15
        y0, y1 = 40, height - 50

        def px(
            x: float, y: float, x0: int = x0, x1: int = x1, y0: int = y0, y1: int = y1, ymax: float = ymax
        ) -> tuple[int, int]:
            return (round(x0 + (x1 - x0) * x / max(xs)), round(y1 - (y1 - y0) * y / ymax))

        cv2.putText(img, title, (x0, 25), font, 0.5, black, 1, cv2.LINE_AA)
        for t in range(6):
            yv = ymax * t / 5
            p = px(0, yv)
            cv2.line(img, (x0, p[1]), (x1, p[1]), grey, 1)
            cv2.putText(img, f"{yv:.1f}", (x0 - 40, p[1] + 4), font, 0.4, black, 1, cv2.LINE_AA)
        for x in xs:
            p = px(x, 0)
            label = "clean" if x == 0 else (paper_label if x == 6 else str(x))
            cv2.putText(img, label, (p[0] - 4 * len(label), y1 + 18), font, 0.4, black, 1, cv2.LINE_AA)
        cv2.putText(img, "severity", ((x0 + x1) // 2 - 30, y1 + 38), font, 0.45, black, 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
        for i, ps in enumerate(pts.values()):
            colour = _PALETTE[i % len(_PALETTE)]
            dx = 0.06 * (i - (len(pts) - 1) / 2)  # side by side, so equal curves stay visible
            line = [px(p[0] + dx, p[key]) for p in ps if p[0] != PAPER]
            for a, b in itertools.pairwise(line):
                cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
            for p in ps:
                x = (6 if p[0] == PAPER else p[0]) + dx
                if key == 1:  # Wilson interval whiskers
                    cv2.line(img, px(x, p[2]), px(x, p[3]), colour, 1)
                cv2.circle(img, px(x, p[key]), 4, colour, -1, cv2.LINE_AA)
    for i, base in enumerate(pts):
        colour = _PALETTE[i % len(_PALETTE)]
        y = 50 + 20 * i
        cv2.line(img, (width - legend_w + 5, y - 4), (width - legend_w + 30, y - 4), colour, 2)
        name = (
            base + ("" if graded[base] else " (1 level)") + (" (no lang.)" if excluded(report, base) else "")
        )
        cv2.putText(
            img,
            name if len(name) <= 24 else name[:21] + "...",
            (width - legend_w + 36, y),
            font,
            0.42,
            black,
            1,
            cv2.LINE_AA,
        )
    return img


def write_curve(report: dict[str, Any], path: Path) -> Path:
    """Write the figure as PNG atomically."""
    import cv2

    from gevrm_cli.utils import atomic_path

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(render_curve(report)[:, :, ::-1]))
    if not ok:  # pragma: no cover - OpenCV always encodes PNG
        raise RuntimeError("PNG encoding failed")
    with atomic_path(path, suffix=".png") as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


def log_rerun(rec: Any, report: dict[str, Any], png: Path | None = None) -> None:
    """Log the figure (``robustness/curve``) and the points as series (``robustness/<perturbation>/...``)."""
    import rerun as rr

    rob = report.get("robustness")
    if not rob:
        return
    if png is not None and Path(png).exists():
        rec.log(
            "robustness/curve",
            rr.EncodedImage(contents=Path(png).read_bytes(), media_type="image/png"),
            static=True,
        )
    for base, ps in curve_points(report).items():
        for x, sr1, _, _, avg_len in ps:
            if x == PAPER:
                continue
            rec.set_time("severity", sequence=int(x))
            rec.log(f"robustness/{base}/success_1", rr.Scalars(sr1))
            rec.log(f"robustness/{base}/avg_len", rr.Scalars(avg_len))
