"""`gevrm export lerobot`: LeRobot v3.0's documented layout, and a round trip through
`gevrm ingest lerobot` (exact for low-dim arrays, within the video codec's error for frames)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data import export_lerobot as ex
from gevrm_cli.data.export_lerobot import LeRobotExportOptions, export_lerobot, frame_tasks
from gevrm_cli.data.ingest.lerobot import LeRobotOptions, ingest_lerobot
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError

# DatasetInfo's fields (lerobot/datasets/utils.py) that a dataset without tools writes.
INFO_KEYS = {
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits",
}  # fmt: skip
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
CAMS = ("rgb_static", "rgb_gripper")


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


@pytest.fixture(scope="module")
def exported(calvin_h5: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "calvin_lerobot"
    export_lerobot(calvin_h5, LeRobotExportOptions(out=out))
    return out


def test_layout_is_lerobot_v3(exported: Path, calvin_h5: Path) -> None:
    info = json.loads((exported / "meta/info.json").read_text())
    assert set(info) == INFO_KEYS and info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    with open_dataset(calvin_h5) as ds:
        assert info["total_frames"] == ds.n_frames and info["total_episodes"] == ds.n_episodes
        assert info["fps"] == 30 and info["splits"] == {"train": f"0:{ds.n_episodes}"}
    feats = info["features"]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1]
    assert feats["action"] == {"dtype": "float32", "shape": [7], "names": None}
    assert feats["observation.state"]["shape"] == [15]  # CALVIN's robot_obs
    v = feats["observation.images.rgb_static"]
    assert v["dtype"] == "video" and v["shape"] == [64, 64, 3] and v["info"]["video.codec"] == "mpeg4"
    for cam in CAMS:
        assert (exported / f"videos/observation.images.{cam}/chunk-000/file-000.mp4").is_file()
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert data.num_rows == info["total_frames"]
    assert (
        str(data.schema.field("timestamp").type) == "float"
        and str(data.schema.field("index").type) == "int64"
    )
    assert data.schema.field("action").type.list_size == 7
    pf = pq.ParquetFile(exported / "data/chunk-000/file-000.parquet")
    assert pf.num_row_groups == info["total_episodes"]  # one row group per episode

    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    need = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
            "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"}  # fmt: skip
    for cam in CAMS:
        need |= {
            f"videos/observation.images.{cam}/{c}"
            for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
        }
    assert need <= set(eps[0]) and "stats/action/q99" in eps[0]
    assert [e["dataset_from_index"] for e in eps] == [0, eps[0]["length"]]
    assert eps[1]["videos/observation.images.rgb_static/from_timestamp"] == pytest.approx(
        eps[0]["length"] / 30
    )

    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # DataFrame index = task
    assert tasks.column("task_index").to_pylist() == list(range(info["total_tasks"]))

    stats = json.loads((exported / "meta/stats.json").read_text())
    assert set(stats) == set(feats)
    for k in stats:
        assert set(stats[k]) == STAT_KEYS, k
    assert np.asarray(stats["observation.images.rgb_static"]["mean"]).shape == (3, 1, 1)
    assert (
        0
        <= np.min(stats["observation.images.rgb_static"]["min"])
        <= np.max(stats["observation.images.rgb_static"]["max"])
        <= 1
    )
    with open_dataset(calvin_h5) as ds:
        assert np.allclose(stats["action"]["mean"], ds.read("actions").astype(np.float32).mean(0), atol=1e-5)


def _round_trip_checks(calvin_h5: Path, lerobot_dir: Path, back: Path) -> None:
    ingest_lerobot(lerobot_dir, LeRobotOptions(out=back))
    with open_dataset(calvin_h5) as a, open_dataset(back) as b:
        assert np.array_equal(a.episode_lengths, b.episode_lengths)
        assert np.array_equal(b.read("actions"), a.read("actions").astype(np.float32))
        assert np.array_equal(b.read("state"), a.read("robot_obs").astype(np.float32))
        assert np.array_equal(b.read("rel_actions"), a.read("rel_actions").astype(np.float32))
        assert np.array_equal(b.read("scene_obs"), a.read("scene_obs").astype(np.float32))
        n = a.n_frames
        assert np.array_equal(b.read("frame_id"), np.concatenate([np.arange(x) for x in a.episode_lengths]))
        for cam in CAMS:
            fa, fb = a.read_frames(cam, 0, n), b.read_frames(cam, 0, n)
            assert fa.shape == fb.shape
            assert _psnr(fa, fb) > 28, cam  # MPEG-4 Part 2 on 32-64 px renders
        # Every frame keeps its instruction (runs of one task become one language window each).
        for e in range(a.n_episodes):
            s0, ln = int(a.episode_starts[e]), int(a.episode_lengths[e])
            assert frame_tasks(a, s0, ln) == frame_tasks(b, s0, ln)


def test_round_trip_through_ingest(exported: Path, calvin_h5: Path, tmp_path: Path) -> None:
    _round_trip_checks(calvin_h5, exported, tmp_path / "back.h5")


def test_files_roll_over_at_the_size_limits(
    calvin_h5: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ex, "DATA_FILE_MB", 0)  # every episode starts a new data and video file
    monkeypatch.setattr(ex, "VIDEO_FILE_MB", 0)
    out = tmp_path / "rolled"
    export_lerobot(calvin_h5, LeRobotExportOptions(out=out))
    assert (out / "data/chunk-000/file-001.parquet").is_file()
    assert (out / "videos/observation.images.rgb_static/chunk-000/file-001.mp4").is_file()
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["data/file_index"] for e in eps] == [0, 1]
    assert eps[1]["videos/observation.images.rgb_static/from_timestamp"] == 0.0
    _round_trip_checks(calvin_h5, out, tmp_path / "back.h5")


def test_frame_tasks_latest_window_wins(calvin_h5: Path) -> None:
    with open_dataset(calvin_h5) as ds:
        lang = ds.lang
        i = int(np.argmax(lang.end - lang.start))
        s, e = int(lang.start[i]), int(lang.end[i])
        t = frame_tasks(ds, s, e - s)
        later = [j for j in range(len(lang)) if s < lang.start[j] < e]
        if not later:
            assert t == [lang.ann[i]] * (e - s)
        else:
            j = max(later, key=lambda j: lang.start[j])
            assert t[int(lang.start[j]) - s] == lang.ann[j]


def test_bad_requests_are_one_line_and_leave_nothing(
    calvin_h5: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x"
    assert run(["export", "lerobot", str(calvin_h5), "--out", str(out), "--action-key", "nope"]) == 2
    assert "no per-frame key 'nope'" in capsys.readouterr().err
    assert run(["export", "lerobot", str(calvin_h5), "--out", str(out), "--cameras", "front"]) == 2
    assert "no camera 'front'" in capsys.readouterr().err
    assert not out.exists() and not out.with_name("x.partial").exists()
    assert (
        run(["export", "lerobot", str(calvin_h5), "--out", str(out), "--cameras", "rgb_gripper", "--json"])
        == 0
    )
    s = json.loads(capsys.readouterr().out)
    assert s["cameras"] == {"rgb_gripper": "observation.images.rgb_gripper"}
    with pytest.raises(DatasetFormatError, match="output exists"):
        export_lerobot(calvin_h5, LeRobotExportOptions(out=out))
    export_lerobot(calvin_h5, LeRobotExportOptions(out=out, overwrite=True, action_key="rel_actions"))
    info = json.loads((out / "meta/info.json").read_text())
    assert "observation.images.rgb_static" in info["features"] and "actions" in info["features"]
