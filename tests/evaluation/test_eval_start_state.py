"""Paired arms start bit-identically: resets that do not depend on history, the per-chain start hash,
an arm mismatch as an error, and --chain-ids."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from evaluation.evalfakes import FakeEnv
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.evaluation.rollout import start_state_hash
from gevrm_cli.evaluation.runner import EvalConfig, run_eval

FAKE_ENV = "evaluation.evalfakes:make_env"


def _trajectory(env: Any, condition: dict[str, Any]) -> list[str]:
    """Start hash, then the hash after random moves and a push down onto the desk with a closed gripper
    (contacts: what an earlier chain leaves cached in pybullet)."""
    from gevrm_cli.sim.scene import state_for_initial_condition

    robot_obs, scene_obs = state_for_initial_condition("D", condition, None)
    rng = np.random.default_rng(0)
    actions = [np.r_[rng.uniform(-1, 1, 6), 1.0] for _ in range(8)] + [
        np.array([0, 0, -1, 0, 0, 0, -1.0])
    ] * 20
    hashes = [start_state_hash(env.reset(robot_obs, scene_obs))]
    for a in actions:
        obs = env.step(a)[0]
    return [*hashes, start_state_hash(obs)]


def test_builtin_reset_does_not_depend_on_what_ran_before() -> None:
    from gevrm_cli.evaluation.sequences import eval_chains
    from gevrm_cli.sim.env import TabletopEnv

    chains = eval_chains(4)
    with (
        TabletopEnv("D", static_size=32, gripper_size=16) as fresh,
        TabletopEnv("D", static_size=32, gripper_size=16) as used,
    ):
        want = _trajectory(fresh, chains[3][0])
        _trajectory(used, chains[0][0])
        assert _trajectory(used, chains[3][0]) == want  # after another chain
        assert _trajectory(used, chains[3][0]) == want  # after itself (the paired arms of --workers 0)


def _start_hashes(out: Path) -> dict[tuple[str, int], str]:
    recs = [json.loads(line) for line in (out / "chains.jsonl").read_text().splitlines()]
    return {(r["arm"], r["chain"]): r["start_hash"] for r in recs}


def test_paired_arms_start_identically_for_any_workers(tmp_path: Path) -> None:
    common = dict(
        policy="random", perturb="rotation", paired=True, chains=2, ep_len=4, static_size=32, gripper_size=16
    )
    runs = {w: run_eval(EvalConfig(workers=w, out=tmp_path / f"w{w}", **common)) for w in (0, 1, 2)}
    hashes = {w: _start_hashes(tmp_path / f"w{w}") for w in runs}
    assert hashes[0] == hashes[1] == hashes[2]
    for c in (0, 1):
        assert hashes[0][("clean", c)] == hashes[0][("rotation", c)]
    assert hashes[0][("clean", 0)] != hashes[0][("clean", 1)]
    meta = runs[0].report["meta"]
    assert meta["start_state_sha256"] == [hashes[0][("clean", 0)], hashes[0][("clean", 1)]]
    assert "start_state_mismatch" not in runs[0].report
    assert (
        runs[0].report["calvin_results"]
        == runs[1].report["calvin_results"]
        == runs[2].report["calvin_results"]
    )


class LeakyEnv(FakeEnv):
    """A simulator whose reset keeps something of the previous chain (like calvin_env's velocities)."""

    def reset_to(self, condition: dict[str, Any]) -> dict[str, Any]:
        leftover = self.t
        obs = super().reset_to(condition)
        obs["scene_obs"][-1] = leftover
        return obs


def make_leaky_env(cfg: Any) -> LeakyEnv:
    return LeakyEnv(cfg)


def test_an_arm_that_starts_differently_is_an_error(tmp_path: Path) -> None:
    cfg = EvalConfig(policy="random", env="evaluation.test_eval_start_state:make_leaky_env", perturb="rotation",
                     paired=True, chains=2, ep_len=3, static_size=16, out=tmp_path)  # fmt: skip
    with pytest.raises(GevrmError, match="started from different states .*paired comparison is invalid"):
        run_eval(cfg)
    report = json.loads((tmp_path / "results.json").read_text())  # kept for inspection
    assert report["start_state_mismatch"][0]["chain"] == 0  # fresh env vs one that ran the clean arm
    # the same env without the leak passes
    run_eval(EvalConfig(**{**cfg.__dict__, "env": FAKE_ENV, "out": tmp_path / "ok"}))


def test_chain_ids_select_and_are_recorded(tmp_path: Path) -> None:
    assert EvalConfig(chain_ids="13,40-42, 7", out=tmp_path).chain_list() == [7, 13, 40, 41, 42]
    assert EvalConfig(chains=3, out=tmp_path).chain_list() == [0, 1, 2]
    for bad in ("x", "5-2", "1000", "3-"):
        with pytest.raises(ConfigError, match="chain_ids"):
            EvalConfig(chain_ids=bad, out=tmp_path)
    r = run_eval(
        EvalConfig(policy="random", env=FAKE_ENV, chain_ids="5,40-41", ep_len=3, static_size=16, out=tmp_path)
    )
    meta = r.report["meta"]
    assert meta["chain_indices"] == [5, 40, 41] and meta["chain_ids"] == "5,40-41"
    assert r.report["arms"]["clean"]["n"] == 3
    from gevrm_cli.evaluation.sequences import eval_chains

    recs = [json.loads(line) for line in (tmp_path / "chains.jsonl").read_text().splitlines()]
    assert {r["chain"]: r["tasks"] for r in recs} == {c: list(eval_chains(1000)[c][1]) for c in (5, 40, 41)}


def test_cli_refuses_chains_with_chain_ids(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from gevrm_cli.cli.app import run

    assert run(["eval", "--chains", "3", "--chain-ids", "1,2", "--out", str(tmp_path)]) == 2
    assert "drop --chains" in capfd.readouterr().err


def test_an_arm_that_moves_the_blocks_may_leave_the_arm_micrometres_off() -> None:
    """object-swap moves blocks on purpose; the contact solver then leaves robot_obs ~1e-6 off (measured
    on chain 5 of the builtin env): within START_ATOL that is the same start, beyond it a mismatch."""
    from gevrm_cli.evaluation.rollout import start_state_parts
    from gevrm_cli.evaluation.store import START_ATOL, start_state_mismatches

    robot, scene = np.linspace(0.1, 1.5, 15), np.linspace(-0.5, 0.5, 24)

    def rec(arm: str, r: np.ndarray, s: np.ndarray, changed: list[str]) -> dict[str, Any]:
        obs = {"rgb_obs": {}, "robot_obs": r, "scene_obs": s}
        return {"arm": arm, "chain": 0, "start_hash": start_state_hash(obs), "start_parts": start_state_parts(obs),
                "start_state": {"robot_obs": r.tolist(), "scene_obs": s.tolist()},
                "start_perturbed": changed}  # fmt: skip

    clean = rec("clean", robot, scene, [])
    swapped = scene[::-1].copy()
    assert start_state_mismatches([clean, rec("object-swap", robot + 1.3e-6, swapped, ["scene_obs"])]) == []
    off = start_state_mismatches([clean, rec("object-swap", robot + 2 * START_ATOL, swapped, ["scene_obs"])])
    assert off[0]["chain"] == 0
    old = rec("object-swap", robot + 1.3e-6, swapped, ["scene_obs"])
    del old["start_state"]  # a record from before start_state: its hash is all there is
    assert start_state_mismatches([clean, old])[0]["chain"] == 0
