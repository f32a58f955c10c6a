"""Closed-loop evaluation on the real builtin pybullet env: expert vs random, perturbation isolation, video, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.evaluation.runner import EvalConfig, run_eval


def test_expert_scores_high_and_random_low(tmp_path: Path) -> None:
    # No cameras: the expert reads the simulator, so rendering would only cost time.
    common = dict(chains=2, ep_len=200, static_size=0, gripper_size=0)
    expert = run_eval(EvalConfig(policy="expert", out=tmp_path / "expert", **common)).report["arms"]["clean"]
    rand = run_eval(EvalConfig(policy="random", out=tmp_path / "random", **common)).report["arms"]["clean"]
    assert expert["errors"] == 0 and rand["errors"] == 0
    assert expert["avg_len"] >= 2.0, expert
    assert rand["avg_len"] <= 0.5, rand
    assert expert["chain_sr"][1] == 1.0


def test_perturbations_touch_only_the_pixels_the_policy_sees(tmp_path: Path) -> None:
    from evaluation.evalfakes import RecordingPolicy

    cfg = EvalConfig(
        policy="evaluation.evalfakes:RecordingPolicy", perturb="all", chains=1, ep_len=4,
        static_size=48, gripper_size=0, out=tmp_path,
    )  # fmt: skip
    result = run_eval(cfg)
    arms = cfg.arms()
    seen = RecordingPolicy.seen
    assert len(seen) == 4 * len(arms)  # in-process, chain-major: clean then each perturbation, 4 steps each
    by_arm = {a: seen[4 * i : 4 * (i + 1)] for i, a in enumerate(arms)}
    clean = by_arm["clean"]
    for arm in arms[1:]:
        changed = 0
        for (obs, lang), (cobs, clang) in zip(by_arm[arm], clean):
            assert lang == clang == "take the blue block and rotate it to the right"
            np.testing.assert_array_equal(obs["robot_obs"], cobs["robot_obs"])
            np.testing.assert_array_equal(obs["scene_obs"], cobs["scene_obs"])
            changed += int(not np.array_equal(obs["rgb_obs"]["rgb_static"], cobs["rgb_obs"]["rgb_static"]))
        assert changed >= 3, f"{arm} should change the image the policy sees"
    recs = [json.loads(line) for line in (tmp_path / "chains.jsonl").read_text().splitlines()]
    assert {(r["completed"], tuple(r["steps"])) for r in recs} == {
        (0, (4,))
    }  # the oracle saw the same episode
    assert all(r["perturb_params"] for r in recs if r["arm"] != "clean")
    assert len({r["policy_seed"] for r in recs}) == 1  # paired: one seed per chain across arms
    assert set(result.report["delta_vs_clean"]) == set(arms[1:])


def test_video_is_perturbed_next_to_clean(tmp_path: Path) -> None:
    cfg = EvalConfig(
        policy="random", perturb="rotation", chains=2, ep_len=3, static_size=32, gripper_size=0,
        out=tmp_path / "eval", video_dir=tmp_path / "video", video_count=1,
    )  # fmt: skip
    run_eval(cfg)
    assert sorted(p.name for p in (tmp_path / "video").iterdir()) == ["rotation_chain0000.mp4"]
    cap = cv2.VideoCapture(str(tmp_path / "video" / "rotation_chain0000.mp4"))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 3 and frames[0].shape == (32, 64, 3)


def test_cli_eval_json_and_errors(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    args = ["eval", "--policy", "random", "--chains", "2", "--ep-len", "5", "--static-size", "0",
            "--gripper-size", "0", "--out", str(out)]  # fmt: skip
    assert run([*args, "--json"]) == 0
    report = json.loads(capfd.readouterr().out)  # stdout is pure JSON (pybullet's C prints go to stderr)
    assert report["arms"]["clean"]["n"] == 2 and report["meta"]["chain_indices"] == [0, 1]
    assert (out / "results.json").is_file() and (out / "results.md").is_file()
    assert run(args) == 2  # out already holds a run: refuse without --resume/--overwrite
    assert "--resume" in capfd.readouterr().err
    assert run([*args, "--resume"]) == 0
    assert "avg len" in capfd.readouterr().out
    assert run([*args, "--overwrite", "--perturb", "blur"]) == 2
    assert run([*args, "--overwrite", "--policy", "nope:Nope"]) == 2


def test_doctor_reports_and_enforces_requirements(capfd: pytest.CaptureFixture[str]) -> None:
    import importlib.util

    assert run(["doctor", "--require", "tiny", "--json"]) == 0
    report = json.loads(capfd.readouterr().out)
    assert report["render"]["tiny"]["ok"] and report["render"]["tiny"]["static_ms"] > 0
    assert report["torch"]["threads"] >= 1 and "cpu" in report["torch"]["devices"]
    assert set(report["weights"]) >= {"fid", "fvd", "lpips", "searched"}
    assert run(["doctor", "--require", "bogus"]) == 2
    if importlib.util.find_spec("calvin_env") is None:
        assert run(["doctor", "--require", "calvin"]) == 1
        captured = capfd.readouterr()
        assert "calvin" in captured.err and "git clone" in captured.out
