"""`gevrm ingest teleop` on the generic teleop format (datasets/teleop.md): exact round trip
against cv2-decoded sources, padding of a final frame, bad input, resume after a kill."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.data.ingest.teleop import TeleopOptions, ingest_teleop, read_csv
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError
from tests.data.ingest_helpers import assert_same_h5, kill_mid_run
from tests.data.samples import make_teleop

LENGTHS = (6, 9, 5)


def decode_video(path: Path) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    return np.stack(frames)


@pytest.fixture(scope="module")
def teleop_src(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_teleop(tmp_path_factory.mktemp("teleop") / "ur5", lengths=LENGTHS)


def test_teleop_round_trip(teleop_src: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.h5"
    s = ingest_teleop(teleop_src, TeleopOptions(out=out))
    assert s.source_format == "teleop" and s.extra == {"empty_instructions": 1, "padded_last_action": 1}
    with open_dataset(out) as ds:
        assert ds.fps == 5.0 and ds.cameras == ["front"] and ds.episode_lengths.tolist() == list(LENGTHS)
        assert ds.attrs["action_space"]["robot"] == "UR5"
        for e in range(3):
            d = teleop_src / f"traj_{e:03d}"
            a, n = int(ds.episode_starts[e]), int(ds.episode_lengths[e])
            if (d / "front.mp4").exists():
                src = decode_video(d / "front.mp4")
            else:
                src = np.stack(
                    [
                        cv2.cvtColor(cv2.imread(str(d / "front" / f"{k}.png")), cv2.COLOR_BGR2RGB)
                        for k in range(n)
                    ]
                )
            np.testing.assert_array_equal(ds.read_frames("front", a, a + n), src)
            acts = np.load(d / "actions.npy") if (d / "actions.npy").exists() else read_csv(d / "actions.csv")
            got = ds.read("actions", a, a + n)
            np.testing.assert_array_equal(got[: len(acts)], acts.astype(np.float32))
            if len(acts) == n - 1:  # final frame: zero motion, gripper (dim 6) held
                assert got[-1, :6].tolist() == [0] * 6 and got[-1, 6] == np.float32(acts[-1, 6])
            np.testing.assert_array_equal(
                ds.read("state", a, a + n), np.load(d / "state.npy").astype(np.float32)
            )
        assert ds.lang.ann == ["pick up the cup 0", "pick up the cup 1", ""]


def test_teleop_bad_inputs(teleop_src: Path, tmp_path: Path) -> None:
    def copy(name: str) -> Path:
        return Path(shutil.copytree(teleop_src, tmp_path / name))

    cases = []
    d = copy("trunc")
    mp4 = d / "traj_002" / "front.mp4"
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    cases.append((d, mp4, ""))
    d = copy("len")
    np.save(d / "traj_000" / "actions.npy", np.zeros((3, 7)))
    cases.append((d, d / "traj_000" / "actions", "mismatched lengths"))
    d = copy("dim")
    np.save(d / "traj_000" / "actions.npy", np.zeros((6, 5)))
    cases.append((d, d / "traj_000" / "actions", "action.dim=7"))
    d = copy("csv")
    p = d / "traj_001" / "actions.csv"
    lines = p.read_text().splitlines()
    lines[2] = "0.1,abc,0,0,0,0,1"
    p.write_text("\n".join(lines) + "\n")
    cases.append((d, p, "line 3: not a number"))
    d = copy("png")
    p = d / "traj_001" / "front" / "4.png"
    p.write_bytes(p.read_bytes()[:40])
    cases.append((d, p, "truncated or corrupt PNG"))
    d = copy("pickled")
    p = d / "traj_000" / "state.npy"
    np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cases.append((d, p, "pickled objects are refused"))
    d = copy("nofps")
    (d / "meta.json").write_text(json.dumps({"cameras": ["front"]}))
    cases.append((d, d / "meta.json", 'missing "fps"'))
    for src, path, problem in cases:
        with pytest.raises(DatasetFormatError) as ei:
            ingest_teleop(src, TeleopOptions(out=tmp_path / f"{src.name}.h5"))
        assert ei.value.path == str(path) and problem in ei.value.problem, str(ei.value)
        assert not (tmp_path / f"{src.name}.h5").exists()
    s = ingest_teleop(tmp_path / "trunc", TeleopOptions(out=tmp_path / "skip.h5", skip_bad=True))
    assert s.episodes == 2 and s.skipped[0][0] == str(tmp_path / "trunc" / "traj_002" / "front.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetFormatError, match="empty folder"):
        ingest_teleop(tmp_path / "empty", TeleopOptions(out=tmp_path / "e.h5"))
    (tmp_path / "other" / "x").mkdir(parents=True)
    with pytest.raises(DatasetFormatError, match="not a teleop dataset"):
        ingest_teleop(tmp_path / "other", TeleopOptions(out=tmp_path / "o.h5"))


def test_teleop_cli(teleop_src: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.h5"
    assert (
        run(
            [
                "ingest",
                "teleop",
                str(teleop_src),
                "--out",
                str(out),
                "--json",
                "--codec",
                "jpeg",
                "--workers",
                "2",
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["frames"] == sum(LENGTHS) and d["cameras"] == {"front": "48x64 jpeg"}
    assert (
        run(["ingest", "teleop", str(teleop_src), "--out", str(tmp_path / "r.h5"), "--require-instruction"])
        == 2
    )
    assert "instruction.txt: missing or empty" in capsys.readouterr().err


def test_teleop_resume_after_kill(tmp_path: Path) -> None:
    src = make_teleop(tmp_path / "src", lengths=(4, 5, 4, 6, 3, 4), size=(16, 24))
    ref, out = tmp_path / "ref.h5", tmp_path / "out.h5"
    ingest_teleop(src, TeleopOptions(out=ref))
    code = f"from gevrm_cli.data.ingest.teleop import TeleopOptions, ingest_teleop; ingest_teleop({str(src)!r}, TeleopOptions(out={str(out)!r}))"
    kill_mid_run(code, out)
    s = ingest_teleop(src, TeleopOptions(out=out, resume=True))
    assert s.resumed_from_item >= 2 and s.episodes == 6
    assert_same_h5(ref, out)
