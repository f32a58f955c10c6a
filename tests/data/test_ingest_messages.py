"""Bad-input messages name exactly what is wrong: a missing LeRobot video says "missing", a
truncated JPEG inside an RLDS record names the record, the camera and the step."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge
from gevrm_cli.data.ingest.lerobot import LeRobotOptions, ingest_lerobot
from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.testing.bridge import bridge_rlds_episode, encode_example, write_tfrecord
from tests.data.samples import make_lerobot


def test_lerobot_missing_and_corrupt_video(tmp_path: Path) -> None:
    root = make_lerobot(tmp_path / "v3", version="v3.0")
    video = next(root.rglob("file-000.mp4"))
    d = Path(shutil.copytree(root, tmp_path / "missing"))
    (d / video.relative_to(root)).unlink()
    with pytest.raises(DatasetFormatError, match=r": missing video file$") as ei:
        ingest_lerobot(d, LeRobotOptions(out=tmp_path / "m.h5"))
    assert ei.value.path == str(d / video.relative_to(root))
    d = Path(shutil.copytree(root, tmp_path / "corrupt"))
    (d / video.relative_to(root)).write_bytes(b"\x00" * 64)
    with pytest.raises(DatasetFormatError, match="cannot open video") as ei:
        ingest_lerobot(d, LeRobotOptions(out=tmp_path / "c.h5"))
    assert "missing" not in ei.value.problem


def test_truncated_jpeg_in_rlds_names_the_step(tmp_path: Path) -> None:
    feats = bridge_rlds_episode(5, np.random.default_rng(0), 0, size=16)
    kind, blobs = feats["steps/observation/image_1"]
    blobs = list(blobs)
    blobs[3] = blobs[3][: len(blobs[3]) // 2]  # cut mid-scan, as a partial download leaves it
    feats["steps/observation/image_1"] = (kind, blobs)
    d = tmp_path / "bridge_dataset" / "1.0.0"
    d.mkdir(parents=True)
    shard = write_tfrecord(d / "bridge_dataset-train.tfrecord-00000-of-00001", [encode_example(feats)])
    with pytest.raises(DatasetFormatError, match="truncated or corrupt JPEG") as ei:
        ingest_bridge(tmp_path / "bridge_dataset", BridgeOptions(out=tmp_path / "b.h5"))
    assert ei.value.path == f"{shard}@0 images1 step 3"
