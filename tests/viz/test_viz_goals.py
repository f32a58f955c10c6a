"""`gevrm viz goals`: generated vs ground truth on one timeline, instruction, per-frame PSNR/SSIM, PNG strip."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
from viz_helpers import rrd_entities, write_generated

from gevrm_cli.cli.app import run
from gevrm_cli.viz.goals import frame_metrics


def test_goals_rrd_has_both_videos_metrics_and_instruction(tmp_path: Path) -> None:
    gen = write_generated(tmp_path / "goals.h5", n=3, t=6, size=16, cond=2)
    rrd = tmp_path / "goals.rrd"
    assert run(["viz", "goals", str(gen), "--save", str(rrd), "--png", str(tmp_path / "png"), "--json"]) == 0
    ents = rrd_entities(rrd)
    for i in range(3):
        for kind in ("generated", "reference"):
            e = ents[f"/sample_{i}/{kind}"]
            assert e["rows"] == 6 and "frame" in e["timelines"]
        assert ents[f"/sample_{i}/instruction"]["static_rows"] == 1
        # metrics only on the 4 generated frames, not on the 2 condition frames
        assert ents[f"/sample_{i}/metrics/psnr"]["rows"] == 4
        assert ents[f"/sample_{i}/metrics/ssim"]["rows"] == 4
    summary = json.loads(rrd.with_suffix(".json").read_text())
    assert summary["samples"] == 3 and 5.0 < summary["mean_psnr"] < 40.0
    strip = cv2.imread(summary["png"])
    assert strip.shape == (3 * (2 * 16 + 2) + 2 * 6, 6 * 16, 3)


def test_frame_metrics_values() -> None:
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    m = frame_metrics(ref, ref)
    assert m is not None
    np.testing.assert_allclose(m["ssim"], 1.0, atol=1e-9)
    assert np.all(m["psnr"] >= 99.0)
    noisy = np.clip(ref.astype(int) + rng.integers(-30, 31, ref.shape), 0, 255).astype(np.uint8)
    assert np.all(frame_metrics(noisy, ref)["psnr"] < 30.0)


def test_sample_selection_and_no_metrics(tmp_path: Path) -> None:
    gen = write_generated(tmp_path / "goals.h5", n=4, t=5, size=8, cond=1)
    rrd = tmp_path / "g.rrd"
    assert run(["viz", "goals", str(gen), "--sample", "2", "--no-metrics", "--save", str(rrd)]) == 0
    ents = rrd_entities(rrd)
    assert "/sample_2/generated" in ents and "/sample_0/generated" not in ents
    assert not any("/metrics/" in k for k in ents)
    assert run(["viz", "goals", str(gen), "--sample", "9", "--save", str(rrd)]) == 2


def test_rejects_wrong_format(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        f.attrs["format"] = "gevrm-dataset"
    assert run(["viz", "goals", str(bad), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "gevrm-generated" in capsys.readouterr().err
    assert not (tmp_path / "x.rrd").exists()
