"""`--envs-per-worker K`: lockstep slots with one batched policy call per step give the unbatched results."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from evaluation.evalfakes import FakeEnv
from evaluation.tinygevrm import make as tiny_gevrm
from gevrm_cli.cli.app import run
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy

FAKE_ENV = "evaluation.evalfakes:make_env"
YAW_ENV = "evaluation.test_lockstep:yaw_fake_env"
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


def test_temporal_ensembling_members_share_one_forward_per_step() -> None:
    from evaluation.test_gevrm_policy import FakePlanner, tiny_model_config

    torch.manual_seed(0)
    model = DiffusionPolicy(tiny_model_config())
    cfg = GevrmPolicyConfig(replan_every=3, condition_frames=2, goal_frames=6, ensemble=0.1)
    first = GevrmPolicy(model, cfg, PlannerGoals(FakePlanner(), cfg))
    batched, single = [first.fork() for _ in range(3)], [first.fork() for _ in range(3)]
    for i, (b, s) in enumerate(zip(batched, single)):
        b.seed(10 + i)
        s.seed(10 + i)
    calls: list[int] = []
    sample = model.sample
    model.sample = lambda *a, **kw: calls.append(len(a[0])) or sample(*a, **kw)  # type: ignore[method-assign]
    for t in range(6):
        obs = [{"rgb_obs": {"rgb_static": np.full((16, 16, 3), 30 * i + 5 * t, np.uint8)}} for i in range(3)]
        want = np.stack([s.step(o, "open the drawer") for s, o in zip(single, obs)])
        del calls[:]
        rows = GevrmPolicy.step_batch(batched, obs, ["open the drawer"] * 3)
        assert calls == [3]  # one forward for the three members, each still averages its own chunks
        np.testing.assert_allclose(rows, want, atol=1e-4)
    assert all(len(b._pending) == len(s._pending) == 4 for b, s in zip(batched, single))


class YawFakeEnv(FakeEnv):
    """The fake env, its progress counted on action dim 5: the one a random diffusion policy varies
    (its other dims saturate at the clip), so subtasks end after different numbers of steps."""

    def step(self, action: np.ndarray) -> dict[str, Any]:
        obs = super().step(action)
        self.progress += float(action[5]) - float(action[0])  # instead of FakeEnv's action[0]
        return obs

    def solved(self, task: str) -> bool:
        return self.progress >= 6.0  # 3-11 steps a subtask: several plans each


def yaw_fake_env(cfg: Any) -> YawFakeEnv:
    return YawFakeEnv(cfg)


class CountingPlanner(Planner):
    """A tiny randomly initialised planner that records the batch size of every generate call."""

    batches: list[int] = []

    def generate(self, cond_frames, instructions, num_frames, **kw):
        type(self).batches.append(len(instructions))
        return super().generate(cond_frames, instructions, num_frames, **kw)


class RecordingGevrm(GevrmPolicy):
    """GEVRM that records every action it returns under the chain's policy seed (one per chain)."""

    actions: dict[int, list[np.ndarray]] = {}

    def seed(self, seed: int) -> None:
        super().seed(seed)
        self.chain_seed = seed
        if getattr(self, "live", False):  # not the seed() of __init__
            type(self).actions[seed] = []

    def step(self, obs, instruction):
        a = super().step(obs, instruction)
        self.actions[self.chain_seed].append(a)
        return a

    @classmethod
    def step_batch(cls, members, obs, instructions):
        rows = super().step_batch(members, obs, instructions)
        for m, row in zip(members, rows):
            cls.actions[m.chain_seed].append(row.copy())
        return rows

    def fork(self) -> RecordingGevrm:
        twin = super().fork()
        twin.live = True
        return twin


def tiny_planned_gevrm() -> RecordingGevrm:
    """Tiny random diffusion policy + tiny random STDiT/VAE planner (`--policy evaluation.test_lockstep:...`)."""
    from evaluation.test_gevrm_policy import tiny_model_config

    torch.manual_seed(0)
    planner = CountingPlanner(PlannerConfig.tiny()).eval()
    model = DiffusionPolicy(tiny_model_config(lowdim=["robot_obs"]))
    cfg = GevrmPolicyConfig(
        replan_every=3, condition_frames=1, goal_frames=5, action_chunk=2, planner_steps=2
    )
    pol = RecordingGevrm(model, cfg, PlannerGoals(planner, cfg))
    pol.live = True
    return pol


def test_planner_goals_in_lockstep_plan_in_one_batch_and_equal_the_unbatched_run(tmp_path: Path) -> None:
    """K = 4 envs: one planner call per step for all envs due to re-plan, one policy forward per step,
    and the same successes and actions as K = 1 (every row draws its noise from its own chain's seed)."""
    base = dict(policy="evaluation.test_lockstep:tiny_planned_gevrm", env=YAW_ENV, chains=6, ep_len=10)
    runs = {}
    for k in (1, 4):
        CountingPlanner.batches, RecordingGevrm.actions = [], {}
        run_eval(EvalConfig(**base, envs_per_worker=k, static_size=16, out=tmp_path / f"k{k}"))
        runs[k] = (list(CountingPlanner.batches), dict(RecordingGevrm.actions))
    assert _chains(tmp_path / "k4") == _chains(tmp_path / "k1")
    assert _results(tmp_path / "k4") == _results(tmp_path / "k1")
    (plans1, acts1), (plans4, acts4) = runs[1], runs[4]
    assert sorted(acts4) == sorted(acts1) and len(acts1) == 6
    for seed, actions in acts1.items():
        assert len(acts4[seed]) == len(actions) > 0
        got, want = np.stack(acts4[seed]), np.stack(actions)
        assert np.array_equal(got[:, 6], want[:, 6])  # the binarised gripper: exactly the same
        # batched vs one-row float rounding: a goal pixel may round to the next uint8 level (~1e-4 here)
        np.testing.assert_allclose(got, want, atol=1e-3)
    assert set(plans1) == {1} and sum(plans4) == len(plans1)  # every plan made, once
    assert max(plans4) > 1 and len(plans4) < len(plans1)  # due envs shared planner calls
    done = [r["completed"] for r in map(json.loads, (tmp_path / "k1" / "chains.jsonl").open())]
    assert max(done) == 5 and min(done) < 5  # chains that succeed and chains that fail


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
