"""CALVIN aggregation, Wilson intervals, paired deltas and the paper-style markdown."""

from __future__ import annotations

import pytest

from gevrm_cli.evaluation import report as rep


def test_wilson_reference_values() -> None:
    assert rep.wilson(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert rep.wilson(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    assert rep.wilson(10, 10) == pytest.approx((0.722467, 1.0), abs=1e-6)
    assert rep.wilson(37, 50) == pytest.approx((0.604468, 0.841285), abs=1e-6)
    assert rep.wilson(0, 0) == (0.0, 1.0)


def _rec(arm: str, chain: int, completed: int, tasks: list[str] | None = None) -> dict:
    return {
        "arm": arm,
        "chain": chain,
        "completed": completed,
        "tasks": tasks or ["a", "b", "c", "d", "e"],
        "error": None,
    }


def test_summarize_arm_counts_like_calvin() -> None:
    recs = [_rec("clean", i, c) for i, c in enumerate([0, 1, 5, 3])]
    s = rep.summarize_arm(recs)
    assert s["n"] == 4 and s["avg_len"] == pytest.approx(2.25)
    assert s["chain_sr"] == {1: 0.75, 2: 0.5, 3: 0.5, 4: 0.25, 5: 0.25}
    assert sum(s["chain_sr"].values()) == pytest.approx(s["avg_len"])  # CALVIN: avg_len = Σ chain_sr
    # a: attempted 4×, failed once (chain 0); b: attempted 3× (chain 1 failed on it); e attempted once, solved
    assert s["task_info"]["a"]["success"] == 3 and s["task_info"]["a"]["total"] == 4
    assert s["task_info"]["b"]["success"] == 2 and s["task_info"]["b"]["total"] == 3
    assert s["task_info"]["e"] == {"success": 1, "total": 1, "rate": 1.0, "ci95": rep.wilson(1, 1)}
    assert s["chain_sr_ci95"][1] == rep.wilson(3, 4)


def test_report_deltas_average_and_markdown() -> None:
    clean = [_rec("clean", i, c) for i, c in enumerate([2, 3, 1, 4])]
    rot = [_rec("rotation", i, c) for i, c in enumerate([1, 3, 0, 2])]
    noise = [_rec("noise", i, c) for i, c in enumerate([2, 2, 1, 1])]
    r = rep.build_report(
        clean + rot + noise, ["clean", "rotation", "noise"], {"policy": {"name": "pol"}, "ep_len": 360}
    )
    d = r["delta_vs_clean"]["rotation"]
    assert d["n_pairs"] == 4 and d["avg_len_delta"] == pytest.approx(-1.0)
    lo, hi = d["avg_len_delta_ci95"]
    assert lo < -1.0 < hi
    assert r["perturbed_average"]["avg_len"] == pytest.approx((1.5 + 1.5) / 2)
    assert not r["comparable_to_published"] and "4 chains" in r["not_comparable_because"][0]
    assert r["calvin_results"]["clean"]["avg_seq_len"] == pytest.approx(2.5)
    md = rep.markdown(r)
    assert "Not comparable" in md
    assert "| Image Rotation | pol | 0.75 | 0.50 | 0.25 | 0.00 | 0.00 | 1.50 |" in md
    assert "| Average | pol |" in md and "-1.00" in md
