"""`gevrm ingest lerobot` on LeRobotDataset v2.1 and v3.0 folders: values against the parquet and
cv2-decoded mp4 sources, bad input, resume after a kill."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from gevrm_cli.cli.app import run  # noqa: E402
from gevrm_cli.data.ingest.lerobot import LeRobotOptions, ingest_lerobot  # noqa: E402
from gevrm_cli.data.reader import open_dataset  # noqa: E402
from gevrm_cli.errors import DatasetFormatError  # noqa: E402
from tests.data.ingest_helpers import assert_same_h5, kill_mid_run  # noqa: E402
from tests.data.samples import make_lerobot, write_video  # noqa: E402

LENGTHS = (6, 8, 5)


def decode_video(path: Path) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    return np.stack(frames)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_lerobot_round_trip(version: str, tmp_path: Path) -> None:
    root = make_lerobot(tmp_path / "ds", version=version, lengths=LENGTHS)
    out = tmp_path / "lr.h5"
    s = ingest_lerobot(root, LeRobotOptions(out=out))
    assert s.source_format == f"lerobot-{version}" and s.extra["empty_instructions"] == 0
    if version == "v2.1":
        videos = [decode_video(p) for p in sorted(root.rglob("episode_*.mp4"))]
        tables = [pq.read_table(p) for p in sorted(root.rglob("episode_*.parquet"))]
    else:
        allv = decode_video(next(root.rglob("file-000.mp4")))
        cuts = np.cumsum((0, *LENGTHS))
        videos = [allv[a:b] for a, b in itertools.pairwise(cuts)]
        t = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
        tables = [t.slice(int(a), int(b - a)) for a, b in itertools.pairwise(cuts)]
    with open_dataset(out) as ds:
        assert ds.fps == 10.0 and ds.cameras == ["top"] and ds.episode_lengths.tolist() == list(LENGTHS)
        assert {"actions", "state", "timestamp", "frame_id"} <= set(ds.keys)
        for e in range(3):
            a, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            np.testing.assert_array_equal(ds.read_frames("top", a, a + n), videos[e])
            tb = tables[e]
            np.testing.assert_array_equal(
                ds.read("actions", a, a + n), np.asarray(tb.column("action").to_pylist(), np.float32)
            )
            np.testing.assert_array_equal(
                ds.read("state", a, a + n), np.asarray(tb.column("observation.state").to_pylist(), np.float32)
            )
            np.testing.assert_array_equal(
                ds.read("timestamp", a, a + n), tb.column("timestamp").to_numpy().astype(np.float64)
            )
            assert ds.read("frame_id", a, a + n).tolist() == list(range(n))
        assert ds.lang.ann == ["pick up the cube", "push the cube left", "pick up the cube"]
        assert ds.lang.start.tolist() == ds.episode_starts.tolist()


def test_lerobot_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_lerobot(tmp_path / "v2", version="v2.1")
    d = Path(shutil.copytree(root, tmp_path / "trunc"))
    p = d / "data" / "chunk-000" / "episode_000001.parquet"
    p.write_bytes(p.read_bytes()[:-20])  # footer gone, as after a crashed LeRobot recording
    with pytest.raises(DatasetFormatError, match="corrupt or truncated parquet") as ei:
        ingest_lerobot(d, LeRobotOptions(out=tmp_path / "t.h5"))
    assert ei.value.path == str(p)
    s = ingest_lerobot(d, LeRobotOptions(out=tmp_path / "skip.h5", skip_bad=True))
    assert s.episodes == 2 and s.skipped[0][0] == str(p)
    d = Path(shutil.copytree(root, tmp_path / "short"))
    v = d / "videos" / "chunk-000" / "observation.images.top" / "episode_000002.mp4"
    write_video(v, decode_video(v)[:3], 10)
    with pytest.raises(DatasetFormatError, match="mismatched lengths: video has 3") as ei:
        ingest_lerobot(d, LeRobotOptions(out=tmp_path / "s.h5"))
    assert ei.value.path == str(v)
    d = Path(shutil.copytree(root, tmp_path / "old"))
    info = json.loads((d / "meta" / "info.json").read_text())
    (d / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DatasetFormatError, match=r"v1\.6 is not supported"):
        ingest_lerobot(d, LeRobotOptions(out=tmp_path / "o.h5"))
    (tmp_path / "nometa" / "data").mkdir(parents=True)
    with pytest.raises(DatasetFormatError, match=r"no meta/info\.json"):
        ingest_lerobot(tmp_path / "nometa", LeRobotOptions(out=tmp_path / "n.h5"))
    assert run(["ingest", "lerobot", str(root), "--out", str(tmp_path / "c.h5"), "--cameras", "wrist"]) == 2
    assert "no camera wrist (has: top)" in capsys.readouterr().err
    assert (
        run(["ingest", "lerobot", str(root), "--out", str(tmp_path / "c.h5"), "--json", "--resize", "16x24"])
        == 0
    )
    assert json.loads(capsys.readouterr().out)["cameras"] == {"top": "16x24 lz4"}


def test_lerobot_resume_after_kill(tmp_path: Path) -> None:
    root = make_lerobot(tmp_path / "v3", version="v3.0", lengths=(4, 5, 3, 6, 4), size=(16, 16))
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    ingest_lerobot(root, LeRobotOptions(out=ref))
    code = f"from gevrm_cli.data.ingest.lerobot import LeRobotOptions, ingest_lerobot; ingest_lerobot({str(root)!r}, LeRobotOptions(out={str(out)!r}))"
    kill_mid_run(code, out)
    s = ingest_lerobot(root, LeRobotOptions(out=out, resume=True))
    assert s.resumed_from_item >= 2 and s.episodes == 5
    assert_same_h5(ref, out)


def test_image_features_and_task_changes(tmp_path: Path) -> None:
    """PNG `image` features stored in the parquet, and a task change inside an episode (two windows)."""
    root = make_lerobot(tmp_path / "img", version="v2.1", lengths=(4, 6))
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.images.top"] = {
        "dtype": "image",
        "shape": [32, 48, 3],
        "names": ["height", "width", "channel"],
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    rng = np.random.default_rng(0)
    pngs = {}
    for e, n in enumerate((4, 6)):
        p = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        imgs = rng.integers(0, 255, (n, 32, 48, 3), dtype=np.uint8)
        pngs[e] = imgs
        blobs = [
            {"bytes": cv2.imencode(".png", cv2.cvtColor(im, cv2.COLOR_RGB2BGR))[1].tobytes(), "path": None}
            for im in imgs
        ]
        t = pq.read_table(p).append_column(
            "observation.images.top",
            pa.array(blobs, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        )
        if e == 1:
            t = t.set_column(
                t.column_names.index("task_index"), "task_index", pa.array([0, 0, 0, 1, 1, 1], pa.int64())
            )
        pq.write_table(t, p)
    shutil.rmtree(root / "videos")
    out = tmp_path / "img.h5"
    ingest_lerobot(root, LeRobotOptions(out=out))
    with open_dataset(out) as ds:
        np.testing.assert_array_equal(ds.read_frames("top", 0, 4), pngs[0])  # PNG: exact
        np.testing.assert_array_equal(ds.read_frames("top", 4, 10), pngs[1])
        assert ds.lang.ann == ["pick up the cube", "pick up the cube", "push the cube left"]
        assert ds.lang.start.tolist() == [0, 4, 7] and ds.lang.end.tolist() == [4, 7, 10]
