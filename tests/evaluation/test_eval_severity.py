"""Severity sweeps, compositions, user perturbations, perturbed cameras and the robustness summary."""

from __future__ import annotations

import hashlib
import inspect
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation import robustness
from gevrm_cli.evaluation.report import build_report
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.evaluation.worker import seed_for
from gevrm_cli.perturb import apply_params

FAKE_ENV = "evaluation.evalfakes:make_env"
TWO_CAM = "evaluation.severityfakes:make_two_camera_env"
RECORDING = "evaluation.evalfakes:RecordingPolicy"
DARKEN = "evaluation.severityfakes:darken"


def _cfg(out: Path, **kw) -> EvalConfig:
    base = dict(policy=RECORDING, env=FAKE_ENV, chains=2, ep_len=5, static_size=24, out=out)
    base.update(kw)
    return EvalConfig(**base)


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]


def _rounded(x: object) -> object:
    """Floats to 10 significant digits: numpy's AVX-512 exp/log differ from its other code paths in
    the last bit, and the hash below must not depend on the CPU."""
    if isinstance(x, float):
        return float(f"{x:.10g}")
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v) for v in x]
    return x


def test_default_severity_gives_the_results_of_before(tmp_path: Path) -> None:
    # sha256[:16] of (arm, chain, completed, steps, perturb_seed, perturb_params), floats rounded, for
    # this run: the same records as the code before severity levels existed (hash 7351e54d0872d74f
    # unrounded, on a CPU without AVX-512)
    before = "2606b120922b3d03"
    for name, kw in (("default", {}), ("paper", {"severity": "paper"})):
        r = run_eval(_cfg(tmp_path / name, perturb="all", **kw))
        keep = [(x["arm"], x["chain"], x["completed"], x["steps"], x["perturb_seed"], _rounded(x["perturb_params"]))
                for x in _records(tmp_path / name)]  # fmt: skip
        assert hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16] == before
        assert list(r.report["arms"]) == ["clean", "shift", "rotation", "color", "occlusion", "noise"]
        assert all("perturb" not in x for x in _records(tmp_path / name))  # records keep their old fields


def test_severity_sweep_arms_seeds_and_parameters(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, perturb="noise,rotation", severity="all")
    names = cfg.arms()
    assert names == ["clean", *(f"rotation@{k}" for k in range(1, 6)), *(f"noise@{k}" for k in range(1, 6))]
    assert _cfg(tmp_path, perturb="rotation", severity="2-4").arms() == [
        "clean",
        "rotation@2",
        "rotation@3",
        "rotation@4",
    ]
    assert _cfg(tmp_path, perturb="rotation", severity="5,paper,1").arms() == [
        "clean",
        "rotation",
        "rotation@1",
        "rotation@5",
    ]
    for bad in ("6", "0-3", "high", "3-1"):
        with pytest.raises(ConfigError, match="severity"):
            _cfg(tmp_path, perturb="rotation", severity=bad)
    run_eval(cfg)
    recs = _records(tmp_path)
    for r in recs:
        if r["arm"].startswith("rotation@"):
            level = int(r["arm"][-1])
            # the same rotation stream on a chain at every level (and as the paper's rotation arm)
            assert r["perturb_seed"] == seed_for(0, r["chain"], "rotation")
            assert r["perturb"] == {"components": ["rotation"], "severity": level,
                                    "seeds": {"rotation": r["perturb_seed"]}}  # fmt: skip
            angle = {1: 5.0, 2: 10.0, 3: 20.0, 4: 30.0, 5: 45.0}[level]
            assert all(p == {"(24, 24)": {"angle": angle}} for p in r["perturb_params"])
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["severity"] == "all" and meta["arm_specs"]["noise@3"] == {
        "components": ["noise"],
        "severity": 3,
    }
    assert meta["perturbations"]["severity_levels"]["rotation"] == [5.0, 10.0, 20.0, 30.0, 45.0]


def test_composition_applies_in_order_and_records_it(tmp_path: Path) -> None:
    from evaluation.evalfakes import RecordingPolicy

    cfg = _cfg(tmp_path, perturb="rotation+noise,noise+rotation", paired=True, chains=1, ep_len=3)
    assert cfg.arms() == ["clean", "rotation+noise", "noise+rotation"]
    run_eval(cfg)
    seen = {a: RecordingPolicy.seen[3 * i : 3 * (i + 1)] for i, a in enumerate(cfg.arms())}
    recs = {r["arm"]: r for r in _records(tmp_path)}
    rn = recs["rotation+noise"]
    assert rn["perturb"]["components"] == ["rotation", "noise"]
    assert recs["noise+rotation"]["perturb"]["components"] == ["noise", "rotation"]
    assert rn["perturb_resample"] == "subtask+step"
    params = rn["perturb_params"][0]
    rot = params["rotation"]["(24, 24)"]
    noise = params["noise"]["(24, 24)"]
    noise = {"blocks": noise["blocks"], "noise": [np.array(b, np.uint8) for b in noise["noise"]]}
    clean0 = seen["clean"][0][0]["rgb_obs"]["rgb_static"]
    expected = apply_params(apply_params(clean0, "rotation", rot), "noise", noise)
    np.testing.assert_array_equal(seen["rotation+noise"][0][0]["rgb_obs"]["rgb_static"], expected)
    assert not np.array_equal(
        seen["rotation+noise"][0][0]["rgb_obs"]["rgb_static"],
        seen["noise+rotation"][0][0]["rgb_obs"]["rgb_static"],
    )
    # the rotation of the composition is the rotation arm's own draw on this chain
    assert rn["perturb"]["seeds"]["rotation"] == seed_for(0, 0, "rotation")
    with pytest.raises(ConfigError, match="twice"):
        _cfg(tmp_path, perturb="noise+noise")
    with pytest.raises(ConfigError, match="perturb"):
        _cfg(tmp_path, perturb="rotation+blur")
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["arm_specs"]["noise+rotation"]["components"] == ["noise", "rotation"]


def test_user_function_is_called_with_severity_and_recorded_by_source_hash(tmp_path: Path) -> None:
    from evaluation import severityfakes

    severityfakes.CALLS.clear()
    cfg = _cfg(tmp_path, perturb=DARKEN, severity="1,5", chains=1, ep_len=3)
    assert cfg.arms() == ["clean", f"{DARKEN}@1", f"{DARKEN}@5"]
    run_eval(cfg)
    sha = hashlib.sha256(inspect.getsource(severityfakes.darken).encode()).hexdigest()
    rec = {r["arm"]: r for r in _records(tmp_path)}[f"{DARKEN}@5"]
    assert rec["perturb"]["user"] == [{"name": DARKEN, "source_sha256": sha, "file": severityfakes.__file__}]
    assert arms_mod.key_extras(cfg.arms()) == {"user_perturbations": {DARKEN: sha}}
    # one subtask of 3 steps per arm: severity passed through, the same draw for the whole subtask
    assert [c[0] for c in severityfakes.CALLS] == [1, 1, 1, 5, 5, 5]
    assert (
        len({c[1] for c in severityfakes.CALLS[:3]}) == 1
        and len({c[1] for c in severityfakes.CALLS[3:]}) == 1
    )
    assert severityfakes.CALLS[3][1] < severityfakes.CALLS[0][1]  # severity 5 darkens more
    meta = json.loads((tmp_path / "results.json").read_text())["meta"]
    assert meta["arm_specs"][f"{DARKEN}@1"]["user"][0]["source_sha256"] == sha
    with pytest.raises(ConfigError, match="cannot load"):
        _cfg(tmp_path, perturb="evaluation.severityfakes:nope")
    with pytest.raises(ConfigError, match="expected uint8"):
        run_eval(_cfg(tmp_path / "bad", perturb="evaluation.severityfakes:wrong_dtype"))


def test_perturb_cameras_choose_which_images_change(tmp_path: Path) -> None:
    from evaluation.evalfakes import RecordingPolicy

    changed = {}
    for choice, cams in arms_mod.CAMERAS.items():
        cfg = _cfg(
            tmp_path / choice,
            env=TWO_CAM,
            perturb="occlusion",
            severity="5",
            chains=1,
            ep_len=2,
            cameras=cams,
        )
        run_eval(cfg)
        clean, pert = RecordingPolicy.seen[:2], RecordingPolicy.seen[2:]
        changed[choice] = {
            cam: not np.array_equal(clean[0][0]["rgb_obs"][cam], pert[0][0]["rgb_obs"][cam])
            for cam in ("rgb_static", "rgb_gripper")
        }
        meta = json.loads((tmp_path / choice / "results.json").read_text())["meta"]
        assert meta["perturbed_cameras"] == list(cams)
    assert changed == {
        "static": {"rgb_static": True, "rgb_gripper": False},
        "gripper": {"rgb_static": False, "rgb_gripper": True},
        "both": {"rgb_static": True, "rgb_gripper": True},
    }
    with pytest.raises(ConfigError, match="gripper"):
        EvalConfig(gripper_size=0, cameras=("rgb_gripper",), perturb="noise")


def _rec(arm: str, chain: int, completed: int) -> dict:
    tasks = ["open_drawer", "move_slider_left", "turn_on_led", "lift_red_block_table", "push_pink_block_left"]
    return {"arm": arm, "chain": chain, "tasks": tasks, "completed": completed, "error": None}


def _report(lens: dict[str, list[int]]) -> dict:
    recs = [_rec(a, c, v) for a, vs in lens.items() for c, v in enumerate(vs)]
    return build_report(recs, list(lens), {"ep_len": 360})


def test_robustness_scores_and_corruption_error_against_a_reference(tmp_path: Path) -> None:
    run_ = _report({"clean": [4, 4], "rotation@1": [3, 3], "rotation@5": [1, 1], "noise@5": [4, 2]})
    ref = _report({"clean": [3, 3], "rotation@1": [2, 2], "rotation@5": [0, 1], "shift@2": [1, 1]})
    rob = robustness.summarize(run_, {**ref, "_path": "ref/results.json"})
    assert rob["table"]["rotation"]["1"]["relative_drop"] == pytest.approx(0.25)
    assert rob["table"]["rotation"]["5"]["relative_drop"] == pytest.approx(0.75)
    assert rob["table"]["noise"]["5"]["delta_vs_clean"]["avg_len_delta"] == pytest.approx(-1.0)
    assert rob["mean_relative_drop"] == pytest.approx((0.25 + 0.75 + 0.25) / 3)
    # E = 1 - len/5: run clean .2, r1 .4, r5 .8; ref clean .4, r1 .6, r5 .9
    assert rob["corruption_error"] == {"rotation": pytest.approx((0.4 + 0.8) / (0.6 + 0.9))}
    assert rob["relative_corruption_error"]["rotation"] == pytest.approx((0.2 + 0.6) / (0.2 + 0.5))
    assert rob["mCE"] == pytest.approx(0.8) and rob["reference"]["matched_severities"] == {
        "rotation": ["1", "5"]
    }
    md = "\n".join(robustness.markdown({**run_, "robustness": rob}))
    assert "| rotation | 5 | 2 | 1.00 [1.00, 1.00] |" in md and "mCE 0.800" in md
    img = robustness.render_curve(run_)
    assert img.shape == (420, 960, 3) and (img != 255).any()


def test_cli_sweep_writes_table_curve_and_compares_to_a_reference(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    base = ["eval", "--policy", "evaluation.severityfakes:RedTopPolicy", "--env", TWO_CAM, "--chains", "3",
            "--ep-len", "6", "--static-size", "24", "--perturb", "rotation,occlusion+noise", "--severity", "1,5",
            "--perturb-cameras", "both"]  # fmt: skip
    assert run([*base, "--out", str(tmp_path / "a")]) == 0
    out = capfd.readouterr().out
    assert "robustness curve:" in out and "mean relative drop" in " ".join(out.split())
    a = json.loads((tmp_path / "a" / "results.json").read_text())
    assert set(a["robustness"]["table"]) == {"rotation", "occlusion+noise"}
    # the red-top policy solves every clean chain; 5° leaves it unharmed, 45° stops it
    assert a["arms"]["clean"]["avg_len"] == 5.0
    assert a["robustness"]["table"]["rotation"]["1"]["relative_drop"] == 0.0
    assert a["robustness"]["table"]["rotation"]["5"]["relative_drop"] == 1.0
    assert a["meta"]["perturbed_cameras"] == ["rgb_static", "rgb_gripper"]
    png = cv2.imread(str(tmp_path / "a" / "robustness.png"))
    assert png is not None and png.shape == (420, 960, 3)
    assert "![robustness curve](robustness.png)" in (tmp_path / "a" / "results.md").read_text()
    # against itself every corruption error is exactly 1 (where errors are nonzero)
    assert (
        run(
            [
                *base,
                "--out",
                str(tmp_path / "b"),
                "--relative-to",
                str(tmp_path / "a" / "results.json"),
                "--json",
            ]
        )
        == 0
    )
    b = json.loads(capfd.readouterr().out)["robustness"]
    assert b["corruption_error"] == {"rotation": pytest.approx(1.0), "occlusion+noise": pytest.approx(1.0)}
    assert run([*base, "--out", str(tmp_path / "c"), "--relative-to", str(tmp_path / "missing.json")]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.json" in err[0] and err[0].startswith("error:")
    assert run([*base, "--out", str(tmp_path / "d"), "--severity", "7"]) == 2
    assert run([*base, "--out", str(tmp_path / "d"), "--perturb-cameras", "left"]) == 2
    assert not (tmp_path / "c").exists() or not (tmp_path / "c" / "chains.jsonl").exists()


def test_rerun_gets_the_curve_and_the_points(tmp_path: Path) -> None:
    from viz.viz_helpers import rrd_entities

    args = ["eval", "--policy", "evaluation.severityfakes:RedTopPolicy", "--env", FAKE_ENV, "--chains", "2",
            "--ep-len", "6", "--static-size", "24", "--perturb", "rotation", "--severity", "1,5", "--rerun",
            "--out", str(tmp_path)]  # fmt: skip
    assert run(args) == 0
    ents = rrd_entities(tmp_path / "rollouts.rrd")
    assert ents["/robustness/curve"]["static_rows"] == 1
    assert "EncodedImage:blob" in ents["/robustness/curve"]["cols"]
    for series in ("success_1", "avg_len"):  # clean (severity 0), 1 and 5
        assert ents[f"/robustness/rotation/{series}"]["rows"] == 3
        assert "severity" in ents[f"/robustness/rotation/{series}"]["timelines"]


def test_sweep_results_do_not_depend_on_workers(tmp_path: Path) -> None:
    kw = dict(policy="evaluation.severityfakes:RedTopPolicy", perturb=f"rotation+noise,{DARKEN}", severity="2,5",
              chains=3, ep_len=6)  # fmt: skip
    r0 = run_eval(_cfg(tmp_path / "w0", workers=0, **kw))
    r2 = run_eval(_cfg(tmp_path / "w2", workers=2, **kw))
    assert r0.report["calvin_results"] == r2.report["calvin_results"]
    assert r0.report["robustness"]["table"] == r2.report["robustness"]["table"]

    def keep(out: Path) -> list:
        return sorted((r["arm"], r["chain"], r["completed"], json.dumps(r["perturb_params"]), json.dumps(r.get("perturb")))
                      for r in _records(out))  # fmt: skip

    assert keep(tmp_path / "w0") == keep(tmp_path / "w2")
    assert {r["completed"] for r in _records(tmp_path / "w0")} != {0}
