"""Against the real calvin_env (mees/calvin_env, a git checkout), in a Python named by GEVRM_CALVIN_PYTHON
or this one when it imports calvin_env; skipped otherwise (CI has none)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gevrm_cli.evaluation.envs import calvin as ad
from gevrm_cli.evaluation.envs import calvin_server
from gevrm_cli.evaluation.runner import EvalConfig, run_eval

PYTHON = os.environ.get("GEVRM_CALVIN_PYTHON") or (
    sys.executable if importlib.util.find_spec("calvin_env") else None
)
pytestmark = pytest.mark.skipif(
    PYTHON is None,
    reason="calvin_env not importable and GEVRM_CALVIN_PYTHON not set (point it at a calvin_env Python)",
)


@pytest.fixture(scope="module")
def described() -> dict:
    r = ad.probe(PYTHON)
    assert r["ok"], r
    return r["describe"]


def test_probe_builds_an_env_and_says_what_ran(described: dict) -> None:
    assert described["env"] == "calvin" and described["renderer"] == "tiny"
    assert described["cameras"] == {"static": [200, 200], "gripper": [84, 84]}
    assert len(described["calvin_env_git"]["commit"]) == 40
    assert set(described["server"]) >= {"python", "numpy", "pybullet"}


def test_no_destructor_noise_on_stderr() -> None:
    p = subprocess.run([PYTHON, calvin_server.__file__, "probe", "--static-size", "0", "--gripper-size", "0"],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Not connected to physics server" not in p.stderr and "Exception ignored" not in p.stderr


def test_paired_eval_on_a_split_without_hydra(described: dict, tmp_path: Path) -> None:
    # A re-packaged dataset root: task_D_D/validation with scene_info.npy but no .hydra folder.
    split = tmp_path / "task_D_D" / "validation"
    split.mkdir(parents=True)
    np.save(split / "scene_info.npy", {"calvin_scene_D": [0, 9]}, allow_pickle=True)
    repo = Path(described["calvin_env"]).parent
    cfg = EvalConfig(policy="random", env="calvin", calvin_root=tmp_path / "task_D_D", calvin_python=Path(PYTHON),
                     calvin_env_repo=repo, perturb="rotation", paired=True, chains=2, ep_len=3, static_size=48,
                     gripper_size=24, out=tmp_path / "eval")  # fmt: skip
    report = run_eval(cfg).report
    env = report["meta"]["env"]
    assert "no .hydra" in env["source"] and env["cameras"] == {"static": [48, 48], "gripper": [24, 24]}
    assert env["render_fingerprint"]["frame"] == "chain 0 start, static camera, 48x48"
    assert "start_state_mismatch" not in report and all(report["meta"]["start_state_sha256"])
    recs = [json.loads(line) for line in (tmp_path / "eval" / "chains.jsonl").read_text().splitlines()]
    by = {(r["arm"], r["chain"]): r["start_hash"] for r in recs}
    assert by[("clean", 0)] == by[("rotation", 0)] and by[("clean", 1)] == by[("rotation", 1)]
    assert report["arms"]["clean"]["errors"] == 0
