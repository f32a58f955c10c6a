"""`gevrm demo --quick` end to end: every artefact exists and parses; a rerun reuses the stages."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from gevrm_cli.cli.app import run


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
    assert {"expert", "gevrm"} <= set(rep["eval"])
    for ev in rep["eval"].values():
        assert "clean" in ev["arms"] and 0.0 <= ev["arms"]["clean"]["avg_len"] <= 5.0

    saved = json.loads((out / "report.json").read_text())
    assert saved["stages"] == rep["stages"]
    md = (out / "report.md").read_text()
    assert "Smoke run" in md and "gevrm collect --scenes A,B,C" in md and "| GEVRM" not in md.splitlines()[0]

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
