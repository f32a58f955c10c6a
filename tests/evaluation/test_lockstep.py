"""`--envs-per-worker K`: lockstep slots with one batched policy call per step give the unbatched results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from evaluation.tinygevrm import make as tiny_gevrm
from gevrm_cli.cli.app import run
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.runner import EvalConfig, run_eval

FAKE_ENV = "evaluation.evalfakes:make_env"
# what may differ between the runs compared here: the settings that must not change results
RUN_SETTINGS = ("envs_per_worker", "workers", "out")


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _results(out: Path) -> dict[str, Any]:
    report = json.loads((out / "results.json").read_text())
    for k in RUN_SETTINGS:
        report["meta"]["config"].pop(k)
    return report


def _chains(out: Path) -> list[tuple]:
    recs = [json.loads(x) for x in (out / "chains.jsonl").read_text().splitlines()]
    return sorted(
        (r["arm"], r["chain"], r["steps"], r["completed"], json.dumps(r["perturb_params"]), r["error"])
        for r in recs
    )


class CountingPolicy:
    """Seeded random steps with a batched ``step_batch`` that records every batch size."""

    batches: list[int] = []

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def fork(self) -> CountingPolicy:
        return CountingPolicy()

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def step(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=7)

    @classmethod
    def step_batch(cls, members: list[CountingPolicy], obs: list, instructions: list) -> np.ndarray:
        cls.batches.append(len(members))
        return np.stack([m.step(o, i) for m, o, i in zip(members, obs, instructions)])


def test_lockstep_results_equal_the_unbatched_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    common = ["--env", FAKE_ENV, "--chains", "5", "--ep-len", "10", "--perturb", "rotation", "--paired"]
    assert run(["eval", "--policy", "random", *common, "--out", str(tmp_path / "k1"), "--json"]) == 0
    assert (
        run(["eval", "--policy", "random", *common, "-k", "3", "--out", str(tmp_path / "k3"), "--json"]) == 0
    )
    capsys.readouterr()
    assert _chains(tmp_path / "k3") == _chains(tmp_path / "k1")
    assert _results(tmp_path / "k3") == _results(tmp_path / "k1")
    assert 0 < _results(tmp_path / "k1")["arms"]["clean"]["avg_len"] < 5


def test_one_batched_call_per_lockstep_step(tmp_path: Path) -> None:
    CountingPolicy.batches = []
    cfg = EvalConfig(
        policy="evaluation.test_lockstep:CountingPolicy", env=FAKE_ENV, chains=3, ep_len=12, envs_per_worker=3
    )
    run_eval(EvalConfig(**{**cfg.__dict__, "out": tmp_path / "k3"}))
    totals = [
        sum(r["steps"]) for r in map(json.loads, (tmp_path / "k3" / "chains.jsonl").read_text().splitlines())
    ]
    # three chains start together; every call holds each chain still running: calls = the longest chain
    assert len(CountingPolicy.batches) == max(totals) and sum(CountingPolicy.batches) == sum(totals)
    assert CountingPolicy.batches[0] == 3 and len(set(totals)) > 1
    run_eval(EvalConfig(**{**cfg.__dict__, "envs_per_worker": 1, "out": tmp_path / "k1"}))
    assert _results(tmp_path / "k3") == _results(tmp_path / "k1")


def test_learned_policy_in_lockstep_equals_unbatched(tmp_path: Path) -> None:
    base = dict(policy="evaluation.tinygevrm:make", env=FAKE_ENV, chains=4, ep_len=10, static_size=16)
    run_eval(EvalConfig(**base, out=tmp_path / "k1"))
    run_eval(EvalConfig(**base, envs_per_worker=4, out=tmp_path / "k4"))
    assert _chains(tmp_path / "k4") == _chains(tmp_path / "k1")
    assert _results(tmp_path / "k4") == _results(tmp_path / "k1")
    assert _results(tmp_path / "k1")["arms"]["clean"]["avg_len"] > 0


def test_gevrm_step_batch_rows_are_the_members_single_steps() -> None:
    first = tiny_gevrm()
    batched = [first.fork() for _ in range(3)]
    single = [first.fork() for _ in range(3)]
    for i, (b, s) in enumerate(zip(batched, single)):
        b.seed(10 + i)
        s.seed(10 + i)
    for t in range(7):
        obs = [{"rgb_obs": {"rgb_static": np.full((16, 16, 3), 30 * i + 5 * t, np.uint8)}} for i in range(3)]
        rows = type(first).step_batch(batched, obs, ["open the drawer"] * 3)
        want = np.stack([s.step(o, "open the drawer") for s, o in zip(single, obs)])
        assert rows.shape == (3, 7)
        np.testing.assert_allclose(rows, want, atol=1e-4)  # batched vs one-row matmul rounding
    for b, s in zip(batched, single):  # the same noise draws from each member's own generator
        assert torch.equal(b._gen.get_state(), s._gen.get_state())
        assert b.n_queries == s.n_queries == 4 and b.n_plans == s.n_plans
    assert not np.allclose(rows[0], rows[1])  # rows really are different members


@pytest.mark.slow
def test_lockstep_inside_worker_processes_equals_the_unbatched_run(tmp_path: Path) -> None:
    base = dict(policy="random", env=FAKE_ENV, chains=5, ep_len=10, perturb="noise", paired=True)
    run_eval(EvalConfig(**base, out=tmp_path / "a"))
    run_eval(EvalConfig(**base, envs_per_worker=2, workers=2, out=tmp_path / "b"))
    assert _chains(tmp_path / "b") == _chains(tmp_path / "a")
    assert _results(tmp_path / "b") == _results(tmp_path / "a")


def test_expert_on_the_builtin_env_in_lockstep(tmp_path: Path) -> None:
    base = dict(policy="expert", chains=3, ep_len=120, static_size=0, gripper_size=0)
    run_eval(EvalConfig(**base, out=tmp_path / "k1"))
    run_eval(EvalConfig(**base, envs_per_worker=3, out=tmp_path / "k3"))
    assert _chains(tmp_path / "k3") == _chains(tmp_path / "k1")
    assert _results(tmp_path / "k3") == _results(tmp_path / "k1")
    assert _results(tmp_path / "k1")["arms"]["clean"]["avg_len"] >= 1


def test_lockstep_refuses_live_recordings(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="envs-per-worker"):
        run_eval(
            EvalConfig(policy="random", env=FAKE_ENV, envs_per_worker=2, out=tmp_path), observer=object()
        )
    with pytest.raises(ConfigError, match="envs_per_worker"):
        EvalConfig(envs_per_worker=0)
