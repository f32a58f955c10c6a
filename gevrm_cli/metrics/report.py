"""Plain-data summaries of metric values, in the layout of the GEVRM paper's Table 1.

Conventions (stated in every result, docs/metrics.md §4.6 asks for it):

* LPIPS / SSIM / PSNR: one value per (video, evaluated frame) against the reference frame at the
  same index. A video's value is the mean over its frames; the summary is mean ± std over videos
  (np.std, ddof 0). With equal frame counts the mean equals the grand mean over all frames.
* FID / FVD: distributional, one number over all samples. The ± is the std over ``splits``
  disjoint random subsets of the videos (DIGAN reports FVD mean ± std over trials); with one
  split there is no std.
* ``fvd_pair``: ||f_g − f_r||² between each generated clip's I3D feature and its reference's
  (the N = 1 "FVD" of common_metrics), mean ± std over videos.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Column order of the paper's Table 1, then the extra metric.
TABLE_ORDER = ("fid", "fvd", "lpips", "ssim", "psnr", "fvd_pair")
LABELS = {
    "fid": "FID",
    "fvd": "FVD",
    "lpips": "LPIPS",
    "ssim": "SSIM",
    "psnr": "PSNR",
    "fvd_pair": "FVD/pair",
}
HIGHER_IS_BETTER = {"fid": False, "fvd": False, "lpips": False, "ssim": True, "psnr": True, "fvd_pair": False}
PER_FRAME = ("lpips", "ssim", "psnr")
DISTRIBUTIONAL = ("fid", "fvd")
STD_OVER = {
    "per_frame": "videos (each video = mean over its evaluated frames), ddof 0",
    "distributional": "disjoint random splits of the videos, ddof 0 (null with one split)",
    "fvd_pair": "videos, ddof 0",
}


@dataclass
class MetricSummary:
    """One metric's headline numbers and where they came from."""

    name: str
    mean: float
    std: float | None
    n: int
    """Videos (per-frame metrics, fvd_pair) or samples per side (FID: frames; FVD: clips)."""
    std_over: str
    implementation: str
    per_timestep: dict[str, list[float | None]] | None = None
    splits: list[float] | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        d: dict[str, object] = {
            "mean": self.mean,
            "std": self.std,
            "n": self.n,
            "higher_is_better": HIGHER_IS_BETTER[self.name],
            "std_over": self.std_over,
            "implementation": self.implementation,
        }
        if self.splits is not None:
            d["splits"] = self.splits
        if self.per_timestep is not None:
            d["per_timestep"] = self.per_timestep
        if self.notes:
            d["notes"] = self.notes
        return d


def summarize_per_frame(name: str, values: np.ndarray, implementation: str) -> MetricSummary:
    """(N, T) per-frame values → mean ± std over per-video means, plus the per-timestep curve."""
    per_video = values.mean(axis=1)
    return MetricSummary(
        name=name,
        mean=float(per_video.mean()),
        std=float(per_video.std()),
        n=int(values.shape[0]),
        std_over=STD_OVER["per_frame"],
        implementation=implementation,
        per_timestep={"mean": values.mean(axis=0).tolist(), "std": values.std(axis=0).tolist()},
    )


def summarize_splits(
    name: str, total: float, split_values: list[float], n: int, implementation: str
) -> MetricSummary:
    """A distributional metric: the value over all samples, ± std over splits when there are several."""
    std = float(np.std(split_values)) if len(split_values) > 1 else None
    return MetricSummary(
        name=name,
        mean=total,
        std=std,
        n=n,
        std_over=STD_OVER["distributional"],
        implementation=implementation,
        splits=split_values if len(split_values) > 1 else None,
    )


def format_value(s: MetricSummary) -> str:
    """'35.70 ± 10.77' with the paper's precision (two decimals; four for values below 1)."""
    digits = 4 if abs(s.mean) < 1 else 2
    text = f"{s.mean:.{digits}f}"
    if s.std is not None:
        text += f" ± {s.std:.{digits}f}"
    return text


def table_row(summaries: dict[str, MetricSummary]) -> tuple[list[str], list[str]]:
    """Header (metric label with ↓/↑) and one row of formatted values, in Table 1 order."""
    names = [n for n in TABLE_ORDER if n in summaries]
    header = [f"{LABELS[n]} ({'↑' if HIGHER_IS_BETTER[n] else '↓'})" for n in names]
    return header, [format_value(summaries[n]) for n in names]


# What must agree for two runs' results to describe the same scored frames.
SAME_SCORING = (
    "n_videos",
    "frames_per_video",
    "evaluated_frames",
    "condition_frames",
    "resolution",
    "inputs",
)


def merge_results(path: str | Path, new: dict) -> tuple[dict, list[str], list[str]]:
    """Merge a run's result into the gevrm-metrics JSON already at ``path``, keyed by metric.

    Returns (merged, kept, dropped): ``kept`` are the earlier file's metrics this run did not compute
    and that were scored on the same inputs and frames (carried over with their settings, weights,
    warnings and per-video values); ``dropped`` are earlier metrics of a different scoring, which
    the new result replaces. A missing or foreign file gives (new, [], []).
    """
    path = Path(path)
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return new, [], []
    if (
        not isinstance(old, dict)
        or old.get("format") != "gevrm-metrics"
        or not isinstance(old.get("metrics"), dict)
    ):
        return new, [], []
    others = [m for m in old["metrics"] if m not in new["metrics"]]
    if not others:
        return new, [], []
    same = all(old.get(k) == new.get(k) for k in SAME_SCORING) and (
        old.get("settings", {}).get("first_scored_frame") == new["settings"]["first_scored_frame"]
    )
    if not same:
        return new, [], others
    merged = dict(new)
    metrics = {**{m: old["metrics"][m] for m in others}, **new["metrics"]}
    merged["metrics"] = {m: metrics[m] for m in sorted(metrics, key=_table_position)}
    old_by_metric = old.get("settings_by_metric") or {m: old.get("settings", {}) for m in old["metrics"]}
    merged["settings_by_metric"] = {
        m: old_by_metric.get(m, {}) if m in others else new["settings"] for m in merged["metrics"]
    }
    merged["settings"] = {**new["settings"], "metrics": list(merged["metrics"])}
    merged["weights"] = {
        **{k: v for k, v in old.get("weights", {}).items() if k not in new["weights"]},
        **new["weights"],
    }
    kept_warnings = [w for w in old.get("warnings", []) if w.split(":", 1)[0] in others]
    merged["warnings"] = list(dict.fromkeys([*kept_warnings, *new["warnings"]]))
    old_pv, new_pv = old.get("per_video", []), new["per_video"]
    if len(old_pv) == len(new_pv):
        merged["per_video"] = [
            {**{k: v for k, v in o.items() if k.split("_per_frame")[0] in others}, **n}
            for o, n in zip(old_pv, new_pv)
        ]
    return merged, others, []


def _table_position(name: str) -> int:
    return TABLE_ORDER.index(name) if name in TABLE_ORDER else len(TABLE_ORDER)
