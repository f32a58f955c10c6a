"""`gevrm viz dataset`: cameras, actions/state and language windows land in the .rrd as expected."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from viz_helpers import n_blueprints, rrd_entities

from gevrm_cli.cli.app import run
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.viz.sinks import partial_path


def test_episode_logged_with_all_streams(calvin_h5: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "ep1.rrd"
    assert run(["viz", "dataset", str(calvin_h5), "--episode", "1", "--save", str(rrd), "--json"]) == 0
    with open_dataset(calvin_h5) as ds:
        n = int(ds.episode_lengths[1])
        lang_in_ep1 = int((ds.lang.episode == 1).sum())
        cams = ds.cameras
    ents = rrd_entities(rrd)
    for cam in cams:
        e = ents[f"/episode_1/cameras/{cam}"]
        assert e["rows"] == n and e["static_rows"] == 1  # media type once, one blob per frame
        assert {"frame", "time", "row"} <= e["timelines"]
        assert "EncodedImage:blob" in e["cols"]
    for key in ("actions/actions", "actions/rel_actions", "state/robot_obs", "state/scene_obs"):
        assert ents[f"/episode_1/{key}"]["rows"] == n
        assert "Scalars:scalars" in ents[f"/episode_1/{key}"]["cols"]
    assert "/episode_1/state/frame_id" not in ents  # index columns are not plotted
    assert ents["/episode_1/lang/current"]["rows"] == n
    assert ents["/episode_1/lang/events"]["rows"] == lang_in_ep1
    assert not any(k.startswith("/episode_0") for k in ents)
    assert n_blueprints(rrd) == 1
    summary = json.loads(rrd.with_suffix(".json").read_text())
    assert summary["frames"] == n and summary["rrd_bytes"] == rrd.stat().st_size
    assert not partial_path(rrd).exists()


def test_task_windows_and_max_frames(calvin_h5: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "drawer.rrd"
    assert run(["viz", "dataset", str(calvin_h5), "--task", "open_drawer", "--save", str(rrd)]) == 0
    with open_dataset(calvin_h5) as ds:
        i = ds.lang.task.index("open_drawer")
        length = int(ds.lang.end[i] - ds.lang.start[i])
    ents = rrd_entities(rrd)
    assert ents["/open_drawer_0/cameras/rgb_static"]["rows"] == length
    rrd2 = tmp_path / "short.rrd"
    assert (
        run(
            [
                "viz",
                "dataset",
                str(calvin_h5),
                "--max-frames",
                "7",
                "--camera",
                "rgb_static",
                "--save",
                str(rrd2),
            ]
        )
        == 0
    )
    ents = rrd_entities(rrd2)
    assert ents["/episode_0/cameras/rgb_static"]["rows"] == 7
    assert "/episode_0/cameras/rgb_gripper" not in ents


def test_default_sink_saves_under_out_without_display(calvin_h5: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert run(["viz", "dataset", str(calvin_h5), "--max-frames", "3", "--out", str(tmp_path / "viz")]) == 0
    files = sorted((tmp_path / "viz").glob("*.rrd"))
    assert [f.name for f in files] == [f"dataset_{calvin_h5.stem}_episode_0.rrd"]


def test_bad_input_is_one_line_error_and_no_file(calvin_h5: Path, tmp_path: Path, capsys) -> None:
    rrd = tmp_path / "bad.rrd"
    assert run(["viz", "dataset", str(calvin_h5), "--episode", "99", "--save", str(rrd)]) == 2
    assert "--episode" in capsys.readouterr().err
    assert run(["viz", "dataset", str(calvin_h5), "--task", "fly_away", "--save", str(rrd)]) == 2
    assert run(["viz", "dataset", str(tmp_path / "missing.h5"), "--save", str(rrd)]) == 2
    assert run(["viz", "dataset", str(calvin_h5), "--save", str(tmp_path / "x.txt")]) == 2
    assert not rrd.exists()


def test_stored_jpeg_passes_through(tmp_path: Path) -> None:
    path = tmp_path / "jpeg.h5"
    rng = np.random.default_rng(0)
    w = DatasetWriter(path, source_format="teleop", fps=10, codec="jpeg", jpeg_quality=90)
    w.begin_episode(source="a")
    w.append({"state": rng.normal(size=(12, 3)), "actions": rng.normal(size=(12, 7))},
             {"cam": rng.integers(0, 255, (12, 24, 24, 3), dtype=np.uint8)})  # fmt: skip
    w.end_episode()
    w.add_lang(episode=0, start=2, end=9, ann="wave", task="wave")
    w.finalize()
    rrd = tmp_path / "j.rrd"
    assert run(["viz", "dataset", str(path), "--save", str(rrd)]) == 0
    ents = rrd_entities(rrd)
    assert ents["/episode_0/cameras/cam"]["rows"] == 12
    assert ents["/episode_0/state/state"]["rows"] == 12
    assert ents["/episode_0/lang/events"]["rows"] == 1
