"""`gevrm demo --quick` end to end: every artefact exists and parses; a rerun reuses the stages."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from gevrm_cli.cli.app import run


def test_demo_budgets_and_the_paper_sweeps_on_the_noise_arm() -> None:
    from gevrm_cli.demo import DemoConfig, plan
    from gevrm_cli.errors import GevrmError

    names = {s.name: s for s in plan(DemoConfig())}
    assert {
        "collect",
        "train-policy",
        "train-policy-state",
        "eval-state",
        "eval-oracle-goals",
        "eval-gevrm",
    } <= set(names)
    assert names["collect"].argv[names["collect"].argv.index("--mode") + 1] == "chains"
    long = {s.name: s for s in plan(DemoConfig(budget="long", tables=True))}
    assert "eval-oracle-goals-d" in long and "eval-gevrm-d" in long
    assert long["collect"].argv[long["collect"].argv.index("--scenes") + 1] == "A,B,C"
    for name in ("eval-steps-20", "eval-chunk-2"):
        argv = long[name].argv
        assert argv[argv.index("--perturb") + 1] == "noise"  # Tables 6 and 7 are measured under noise
    assert long["eval-gevrm"].argv[long["eval-gevrm"].argv.index("--perturb") + 1] == "all"
    with pytest.raises(GevrmError, match="budget"):
        DemoConfig(budget="huge")


@pytest.mark.slow
def test_quick_demo_artifacts_and_reuse(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert run(["demo", "--quick", "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["quick"] is True and rep["meaningful"] is False
    names = [s["name"] for s in rep["stages"]]
    assert names[:4] == ["collect", "collect-heldout", "ingest", "ingest-heldout"] and "eval-gevrm" in names
    assert all(s["status"] == "done" for s in rep["stages"])
    assert {"ssim", "psnr"} <= set(rep["goal_metrics"])
    gq = rep["goal_quality"]  # VAE reconstruction vs planner prediction, training vs held-out scene
    assert {
        "vae-train",
        "planner-train",
        "vae-heldout",
        "planner-heldout",
        "copy-train",
        "copy-heldout",
    } <= set(gq)
    assert all(0.0 <= gq[k]["ssim"]["mean"] <= 1.0 for k in gq)
    assert {"expert", "gevrm", "state", "oracle-goals"} <= set(rep["eval"])
    for ev in rep["eval"].values():
        assert "clean" in ev["arms"] and 0.0 <= ev["arms"]["clean"]["avg_len"] <= 5.0

    saved = json.loads((out / "report.json").read_text())
    assert saved["stages"] == rep["stages"]
    md = (out / "report.md").read_text()
    assert (
        "Smoke run" in md
        and "Goal quality by source" in md
        and "gevrm collect --scenes A --mode chains" in md
        and "| GEVRM" not in md.splitlines()[0]
    )

    from tests.viz.viz_helpers import rrd_entities

    ents = rrd_entities(out / "goals.rrd")
    assert any("generated" in e for e in ents) and any("reference" in e or "ground" in e for e in ents), (
        sorted(ents)
    )

    videos = sorted((out / "videos").glob("*.mp4"))
    assert videos
    cap = cv2.VideoCapture(str(videos[0]))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.ndim == 3

    # second run: nothing is redone
    assert run(["demo", "--quick", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert [s["status"] for s in again["stages"]] == ["reused"] * len(names)
