"""`gevrm ingest bridge` on raw and numpy Bridge data: exact round trip, relabelling, language,
bad input, malicious pickles, and resume after a kill -9."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge
from gevrm_cli.data.ingest.bridge_common import binarize_gripper
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError, UnsafePickleError
from gevrm_cli.testing.bridge import make_bridge_raw
from tests.data.ingest_helpers import assert_same_h5, kill_mid_run
from tests.data.samples import make_bridge_numpy

LENGTHS = (6, 9, 5)


def trajs(root: Path) -> list[Path]:
    return sorted(root.rglob("traj_group0/traj*"), key=lambda p: int(p.name[4:]))


def reference_actions(state: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """jaxrl_m relabelling, written from its docstring: movement = next_state - state, gripper
    scanned backwards from the last raw value; plus our hold row for the final frame."""
    g = raw[:, 6]
    new = np.empty_like(g)
    carry = g[-1]
    for i in reversed(range(len(g))):
        if not (0.05 <= g[i] <= 0.95):
            carry = float(g[i] > 0.95)
        new[i] = carry
    out = np.zeros((len(state), 7))
    out[:-1, :6] = state[1:, :6] - state[:-1, :6]
    out[:-1, 6] = new
    out[-1, 6] = new[-1]
    return out


@pytest.fixture(scope="module")
def raw_src(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_bridge_raw(tmp_path_factory.mktemp("bridge_raw"), lengths=LENGTHS)


def test_binarize_gripper_matches_jaxrl_m_rule() -> None:
    g = np.array([1.0, 0.97, 0.5, 0.2, 0.01, 0.0, 0.5, 0.99, 0.6, 0.7])
    assert binarize_gripper(g).tolist() == [1, 1, 0, 0, 0, 0, 1, 1, 0.7, 0.7]


def test_raw_round_trip_exact(raw_src: Path, tmp_path: Path) -> None:
    out = tmp_path / "raw.h5"
    summary = ingest_bridge(raw_src, BridgeOptions(out=out, codec="zstd"))
    assert summary.source_format == "bridge-raw"
    assert summary.extra["empty_instructions"] == 1  # traj1 has no lang.txt
    with open_dataset(out) as ds:
        assert ds.n_episodes == 3 and ds.episode_lengths.tolist() == [t + 1 for t in LENGTHS]
        assert ds.cameras == ["images0", "images1"] and ds.fps == 5.0
        for e, traj in enumerate(trajs(raw_src)):
            a, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            for cam in ("images0", "images1"):
                src = np.stack(
                    [
                        cv2.cvtColor(cv2.imread(str(traj / cam / f"im_{t}.jpg")), cv2.COLOR_BGR2RGB)
                        for t in range(n)
                    ]
                )
                np.testing.assert_array_equal(ds.read_frames(cam, a, a + n), src)
            obs = pickle.loads((traj / "obs_dict.pkl").read_bytes())
            raw = np.stack([p["actions"] for p in pickle.loads((traj / "policy_out.pkl").read_bytes())])
            np.testing.assert_array_equal(ds.read("state", a, a + n), obs["full_state"].astype(np.float32))
            np.testing.assert_array_equal(ds.read("raw_actions", a, a + n - 1), raw.astype(np.float32))
            np.testing.assert_allclose(
                ds.read("actions", a, a + n), reference_actions(obs["full_state"], raw), atol=1e-6
            )
            assert ds.read("frame_id", a, a + n).tolist() == list(range(n))
        lang = ds.lang
        assert lang.ann == ["open the drawer 0", "", "put the pot in the drawer 2"]
        assert lang.task == ["drawer_pnp"] * 3
        assert lang.start.tolist() == ds.episode_starts.tolist()
        assert (lang.end - lang.start).tolist() == ds.episode_lengths.tolist()


def test_instruction_from_path_and_paraphrases(raw_src: Path, tmp_path: Path) -> None:
    s = ingest_bridge(
        raw_src, BridgeOptions(out=tmp_path / "a.h5", instruction_from_path=True, all_paraphrases=True)
    )
    assert s.extra["empty_instructions"] == 0 and s.extra["instructions_from_path"] == 1
    with open_dataset(tmp_path / "a.h5") as ds:
        # traj0: two paraphrases (the confidence line dropped), traj1: from the task folder
        assert ds.lang.ann == [
            "open the drawer 0",
            "pull the drawer open 0",
            "drawer pnp",
            "put the pot in the drawer 2",
        ]
        assert ds.lang.episode.tolist() == [0, 0, 1, 2]


def test_latency_fix_for_old_data(tmp_path: Path) -> None:
    src = make_bridge_raw(tmp_path / "old", lengths=(5, 6), cameras=1, date="2021-06-01_10-00-00")
    s = ingest_bridge(src, BridgeOptions(out=tmp_path / "old.h5"))
    assert s.extra["latency_shifted"] == 2
    with open_dataset(tmp_path / "old.h5") as ds:
        assert ds.episode_lengths.tolist() == [5, 6]  # first frame dropped
        traj0 = trajs(src)[0]
        first = cv2.cvtColor(cv2.imread(str(traj0 / "images0" / "im_1.jpg")), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(ds.read_frames("images0", 0, 1)[0], first)
        assert ds.read("frame_id", 0, 5).tolist() == [1, 2, 3, 4, 5]
        raw = np.stack([p["actions"] for p in pickle.loads((traj0 / "policy_out.pkl").read_bytes())])
        np.testing.assert_array_equal(
            ds.read("raw_actions", 0, 4), raw[:4].astype(np.float32)
        )  # last action dropped


def test_jpeg_codec_within_tolerance(raw_src: Path, tmp_path: Path) -> None:
    out = tmp_path / "j.h5"
    ingest_bridge(raw_src, BridgeOptions(out=out, codec="jpeg", jpeg_quality=95, cameras=("images0",)))
    traj = trajs(raw_src)[0]
    with open_dataset(out) as ds:
        assert ds.cameras == ["images0"]
        got = ds.read_frames("images0", 0, 7).astype(int)
    src = np.stack(
        [cv2.cvtColor(cv2.imread(str(traj / "images0" / f"im_{t}.jpg")), cv2.COLOR_BGR2RGB) for t in range(7)]
    )
    assert np.abs(got - src).mean() < 2.0


def test_numpy_round_trip(tmp_path: Path) -> None:
    src = make_bridge_numpy(tmp_path / "np", lengths=(6, 4))
    out = tmp_path / "np.h5"
    s = ingest_bridge(src, BridgeOptions(out=out))
    assert s.source_format == "bridge-numpy" and s.extra["empty_instructions"] == 1
    trajs_np = np.load(next(src.rglob("out.npy")), allow_pickle=True)
    with open_dataset(out) as ds:
        assert ds.episode_lengths.tolist() == [7, 5]
        for e, t in enumerate(trajs_np):
            a, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            steps = [*t["observations"], t["next_observations"][-1]]
            np.testing.assert_array_equal(
                ds.read_frames("images1", a, a + n), np.stack([s["images1"] for s in steps])
            )
            state = np.stack([s["state"] for s in steps])
            np.testing.assert_array_equal(ds.read("state", a, a + n), state.astype(np.float32))
            np.testing.assert_allclose(
                ds.read("actions", a, a + n), reference_actions(state, np.stack(t["actions"])), atol=1e-6
            )
        assert ds.lang.ann == ["open the drawer 0", ""]
    val = next(src.rglob("out.npy")).parent.parent / "val"
    val.mkdir()
    make_bridge_numpy(tmp_path / "v", lengths=(3,))
    shutil.copy(next((tmp_path / "v").rglob("out.npy")), val / "out.npy")
    assert ingest_bridge(src, BridgeOptions(out=tmp_path / "all.h5")).episodes == 3
    assert ingest_bridge(src, BridgeOptions(out=tmp_path / "val.h5", split="val")).frames == 4


# --------------------------------------------------------------------------- bad input
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_bad_inputs_name_the_file(raw_src: Path, tmp_path: Path) -> None:
    cases = {}
    d = _copy(raw_src, tmp_path / "trunc")
    jpg = trajs(d)[1] / "images0" / "im_3.jpg"
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 2])
    cases["trunc"] = (d, jpg, "truncated or corrupt JPEG")
    d = _copy(raw_src, tmp_path / "pkl")
    pkl = trajs(d)[0] / "obs_dict.pkl"
    pkl.write_bytes(pkl.read_bytes()[:50])
    cases["pkl"] = (d, pkl, "corrupt pickle")
    d = _copy(raw_src, tmp_path / "len")
    for cam in ("images0", "images1"):
        (trajs(d)[2] / cam / "im_5.jpg").unlink()  # 5 frames for 5 actions
    cases["len"] = (d, trajs(d)[2] / "obs_dict.pkl", "mismatched lengths")
    d = _copy(raw_src, tmp_path / "shape")
    p = trajs(d)[0] / "obs_dict.pkl"
    obs = pickle.loads(p.read_bytes())
    obs["full_state"] = obs["full_state"][:, :5]
    p.write_bytes(pickle.dumps(obs))
    cases["shape"] = (d, p, "expected (T, 7)")
    for name, (src, path, problem) in cases.items():
        with pytest.raises(DatasetFormatError) as ei:
            ingest_bridge(src, BridgeOptions(out=tmp_path / f"{name}.h5"))
        assert ei.value.path == str(path) and problem in ei.value.problem, (name, str(ei.value))
        assert not (tmp_path / f"{name}.h5").exists()
    # --skip-bad: the bad trajectory is left out and listed
    s = ingest_bridge(cases["trunc"][0], BridgeOptions(out=tmp_path / "skip.h5", skip_bad=True))
    assert s.episodes == 2 and [p for p, _ in s.skipped] == [str(cases["trunc"][1])]


def test_frame_size_change_names_the_trajectory(tmp_path: Path) -> None:
    src = make_bridge_raw(tmp_path / "a", lengths=(3, 4, 3), cameras=1, size=(24, 32))
    other = make_bridge_raw(tmp_path / "b", lengths=(3, 4), cameras=1, size=(30, 40))
    bad = trajs(src)[1]
    shutil.rmtree(bad)
    shutil.copytree(trajs(other)[1], bad)
    with pytest.raises(
        DatasetFormatError, match="images0 frames are 30x40x3, the first episode's are 24x32x3"
    ) as ei:
        ingest_bridge(src, BridgeOptions(out=tmp_path / "x.h5"))
    assert ei.value.path == str(bad)
    assert ingest_bridge(src, BridgeOptions(out=tmp_path / "s.h5", skip_bad=True)).episodes == 2
    assert ingest_bridge(src, BridgeOptions(out=tmp_path / "r.h5", resize=(24, 32))).episodes == 3


def test_numpy_bad_trajectory_and_malicious_npy(tmp_path: Path) -> None:
    src = make_bridge_numpy(tmp_path / "np", lengths=(4, 5, 3))
    f = next(src.rglob("out.npy"))
    trajs_np = np.load(f, allow_pickle=True)
    trajs_np[1]["actions"] = trajs_np[1]["actions"][:-2]  # 3 actions for 5 observations
    np.save(f, trajs_np, allow_pickle=True)
    with pytest.raises(
        DatasetFormatError, match="mismatched lengths: 5 observations, 5 next_observations, 3 actions"
    ) as ei:
        ingest_bridge(src, BridgeOptions(out=tmp_path / "a.h5"))
    assert ei.value.path == f"{f}[1]"
    s = ingest_bridge(src, BridgeOptions(out=tmp_path / "b.h5", skip_bad=True))
    assert s.episodes == 2 and s.skipped == [(f"{f}[1]", ei.value.problem)]
    marker = tmp_path / "pwned"
    evil = np.empty(1, dtype=object)
    evil[0] = {"observations": _Evil(marker)}
    np.save(f, evil, allow_pickle=True)
    with pytest.raises(UnsafePickleError):
        ingest_bridge(src, BridgeOptions(out=tmp_path / "c.h5"))
    assert not marker.exists()


def test_empty_and_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetFormatError, match="empty folder"):
        ingest_bridge(tmp_path / "empty", BridgeOptions(out=tmp_path / "e.h5"))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("hi")
    with pytest.raises(DatasetFormatError, match="not a Bridge dataset"):
        ingest_bridge(tmp_path / "other", BridgeOptions(out=tmp_path / "o.h5"))
    with pytest.raises(DatasetFormatError, match="no TFRecord shards"):
        ingest_bridge(tmp_path / "other", BridgeOptions(out=tmp_path / "o.h5", format="rlds"))


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused(raw_src: Path, tmp_path: Path) -> None:
    d = _copy(raw_src, tmp_path / "evil")
    marker = tmp_path / "pwned"
    p = trajs(d)[1] / "policy_out.pkl"
    p.write_bytes(pickle.dumps([{"actions": _Evil(marker)}]))
    with pytest.raises(UnsafePickleError, match="refused") as ei:
        ingest_bridge(d, BridgeOptions(out=tmp_path / "evil.h5"))
    assert ei.value.path == str(p)
    assert not marker.exists()


def test_cli_bridge(raw_src: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.h5"
    assert (
        run(
            [
                "ingest",
                "bridge",
                str(raw_src),
                "--out",
                str(out),
                "--json",
                "--workers",
                "2",
                "--resize",
                "24x32",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["episodes"] == 3 and d["extra"]["empty_instructions"] == 1
    assert json.loads(out.with_suffix(".ingest.json").read_text())["frames"] == sum(LENGTHS) + 3
    with open_dataset(out) as ds:
        assert ds.read_frames("images0", 0, 1).shape == (1, 24, 32, 3)
    assert run(["ingest", "bridge", str(raw_src), "--out", str(out)]) == 2  # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err


# --------------------------------------------------------------------------- resume
def test_resume_after_kill_equals_uninterrupted(tmp_path: Path) -> None:
    src = make_bridge_raw(tmp_path / "src", lengths=(3, 4, 3, 5, 3, 4), cameras=1, size=(24, 32))
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    ingest_bridge(src, BridgeOptions(out=ref))
    code = (
        "from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge; "
        f"ingest_bridge({str(src)!r}, BridgeOptions(out={str(out)!r}))"
    )
    kill_mid_run(code, out)
    s = ingest_bridge(src, BridgeOptions(out=out, resume=True))
    assert s.resumed_from_item >= 2 and s.episodes == 6
    assert_same_h5(ref, out)
