"""`gevrm ingest calvin`: exact round trip, every codec, bad input, resume after kill."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.data.safe_pickle import load_npy
from gevrm_cli.errors import DatasetFormatError


def _frame(root: Path, fid: int) -> dict[str, np.ndarray]:
    with np.load(root / f"episode_{fid:07d}.npz") as z:
        return {k: z[k] for k in z.files}


def test_lossless_round_trip_is_exact(calvin_split: Path, calvin_h5: Path) -> None:
    segs = np.load(calvin_split / "ep_start_end_ids.npy")
    with open_dataset(calvin_h5) as ds:
        assert ds.n_episodes == 2 and ds.n_frames == int((segs[:, 1] - segs[:, 0] + 1).sum())
        assert list(ds.episode_lengths) == [60, 72]
        assert ds.episode_scene == ["D", "D"]
        fids = ds.read("frame_id")
        for row in (0, 59, 60, ds.n_frames - 1):
            src = _frame(calvin_split, int(fids[row]))
            for cam in ("rgb_static", "rgb_gripper"):
                np.testing.assert_array_equal(ds.read_frames(cam, row, row + 1)[0], src[cam])
            for k in ("actions", "rel_actions", "robot_obs", "scene_obs"):
                got = ds.read(k, row, row + 1)[0]
                assert got.dtype == np.float64  # real files are float64; kept as is
                np.testing.assert_array_equal(got, src[k])
        assert ds.meta("statistics.yaml") == (calvin_split / "statistics.yaml").read_text()
        st = ds.stats["rel_actions"]
        assert {"mean", "std", "min", "max", "q01", "q99"} <= set(st) and len(st["q99"]) == 7


def test_language_windows_map_to_rows(calvin_split: Path, calvin_h5: Path) -> None:
    ann = load_npy(calvin_split / "lang_annotations" / "auto_lang_ann.npy")
    with open_dataset(calvin_h5) as ds:
        lang = ds.lang
        assert len(lang) == len(ann["language"]["ann"]) == 4
        fids = ds.read("frame_id")
        for i, (a, e) in enumerate(ann["info"]["indx"]):
            assert fids[lang.start[i]] == a
            assert lang.end[i] - lang.start[i] == e - a  # end exclusive, as written by the annotator
            assert lang.ann[i] == ann["language"]["ann"][i] and lang.task[i] == ann["language"]["task"][i]
            s = ds.episode_starts[lang.episode[i]]
            assert s <= lang.start[i] and lang.end[i] <= s + ds.episode_lengths[lang.episode[i]]
        emb = ds.lang_embeddings()
        np.testing.assert_allclose(emb, ann["language"]["emb"][:, 0])


@pytest.mark.parametrize("codec", ["gzip", "lzf", "none", "jpeg", "png"])
def test_every_codec_decodes_the_same_way(
    calvin_split: Path, calvin_h5: Path, tmp_path: Path, codec: str
) -> None:
    out = tmp_path / f"{codec}.h5"
    ingest_calvin(calvin_split, CalvinOptions(out=out, codec=codec, frame_range=(100, 140)))
    with open_dataset(out) as ds, open_dataset(calvin_h5) as ref:
        assert ds.camera_info("rgb_static")["codec"] == codec
        got = ds.read_frames("rgb_static", 0, 41)
        want = ref.read_frames("rgb_static", 0, 41)
        assert got.shape == want.shape == (41, 64, 64, 3) and got.dtype == np.uint8
        if codec == "jpeg":
            assert np.abs(got.astype(int) - want).mean() < 3.0
        else:
            np.testing.assert_array_equal(got, want)


def test_resize_and_camera_selection(calvin_split: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.h5"
    assert (
        run(
            [
                "ingest",
                "calvin",
                str(calvin_split),
                "--out",
                str(out),
                "--resize",
                "32x48",
                "--cameras",
                "rgb_static",
                "--json",
            ]
        )
        == 0
    )
    with open_dataset(out) as ds:
        assert ds.cameras == ["rgb_static"]
        assert ds.read_frames("rgb_static", 0, 2).shape == (2, 32, 48, 3)
    summary = json.loads(out.with_suffix(".ingest.json").read_text())
    assert summary["frames"] == 132 and summary["windows"] == 4


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_inputs_name_the_file(calvin_split: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetFormatError, match="not a folder"):
        ingest_calvin(tmp_path / "nope", CalvinOptions(out=tmp_path / "x.h5"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetFormatError, match="no episode_XXXXXXX.npz"):
        ingest_calvin(tmp_path / "empty", CalvinOptions(out=tmp_path / "x.h5"))

    d = _copy(calvin_split, tmp_path / "nolang")
    (d / "lang_annotations" / "auto_lang_ann.npy").unlink()
    with pytest.raises(DatasetFormatError, match=r"auto_lang_ann\.npy: missing"):
        ingest_calvin(d, CalvinOptions(out=tmp_path / "x.h5"))
    ingest_calvin(d, CalvinOptions(out=tmp_path / "nolang.h5", require_lang=False))

    d = _copy(calvin_split, tmp_path / "hole")
    (d / "episode_0000120.npz").unlink()
    with pytest.raises(DatasetFormatError, match=r"episode_0000120\.npz: segment 0 .* missing"):
        ingest_calvin(d, CalvinOptions(out=tmp_path / "x.h5"))

    d = _copy(calvin_split, tmp_path / "trunc")
    p = d / "episode_0000130.npz"
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(DatasetFormatError, match=r"episode_0000130\.npz: corrupt or truncated"):
        ingest_calvin(d, CalvinOptions(out=tmp_path / "x.h5"))
    assert not (tmp_path / "x.h5").exists()  # nothing half-written at the final name

    # --skip-bad: the bad frame is skipped, listed, and splits its segment into two episodes
    s = ingest_calvin(d, CalvinOptions(out=tmp_path / "skip.h5", skip_bad=True))
    assert [p for p, _ in s.skipped] == [str(p)]
    with open_dataset(tmp_path / "skip.h5") as ds:
        assert ds.n_frames == 131 and list(ds.episode_lengths) == [30, 29, 72]

    d = _copy(calvin_split, tmp_path / "shape")
    z = _frame(d, 105)
    z["robot_obs"] = z["robot_obs"][:10]
    np.savez_compressed(d / "episode_0000105.npz", **z)
    with pytest.raises(DatasetFormatError, match=r"episode_0000105\.npz: robot_obs has shape \(10,\)"):
        ingest_calvin(d, CalvinOptions(out=tmp_path / "x.h5"))


def test_cli_error_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["ingest", "calvin", str(tmp_path), "--out", str(tmp_path / "o.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(tmp_path) in err[0]


def test_existing_output_needs_overwrite(calvin_split: Path, calvin_h5: Path) -> None:
    with pytest.raises(DatasetFormatError, match="--overwrite"):
        ingest_calvin(calvin_split, CalvinOptions(out=calvin_h5))


def _datasets(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[...]) if isinstance(v, h5py.Dataset) else None)
    return out


def test_resume_after_kill_equals_uninterrupted(tmp_path: Path) -> None:
    from gevrm_cli.testing.calvin import make_calvin_split

    src = make_calvin_split(
        tmp_path / "big", segments=((0, 599), (1000, 1399)), static_size=32, gripper_size=16
    )
    ref = tmp_path / "ref.h5"
    ingest_calvin(src, CalvinOptions(out=ref))
    out = tmp_path / "out.h5"
    cmd = [
        sys.executable,
        "-c",
        "from gevrm_cli.cli.app import main; main()",
        "ingest",
        "calvin",
        str(src),
        "--out",
        str(out),
        "--json",
    ]
    env = {**os.environ, "GEVRM_TEST_ITEM_DELAY": "0.3"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sidecar = out.with_name(out.name + ".partial.json")
    deadline = time.time() + 60
    while time.time() < deadline and not (
        sidecar.exists() and json.loads(sidecar.read_text())["state"]["next_item"] >= 2
    ):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists() and sidecar.exists()
    assert run(["ingest", "calvin", str(src), "--out", str(out), "--resume", "--json"]) == 0
    summary = json.loads(out.with_suffix(".ingest.json").read_text())
    assert summary["resumed_from_item"] >= 2
    a, b = _datasets(ref), _datasets(out)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
