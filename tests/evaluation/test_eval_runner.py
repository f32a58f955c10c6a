"""run_eval's bookkeeping on a deterministic fake env: workers, resume after kill, sharding, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.evaluation.worker import seed_for

TESTS = Path(__file__).resolve().parents[1]
FAKE_ENV = "evaluation.evalfakes:make_env"
SLOW = "evaluation.evalfakes:SlowRandomPolicy"


def _cfg(out: Path, **kw) -> EvalConfig:
    base = dict(policy=SLOW, env=FAKE_ENV, chains=6, ep_len=6, static_size=16, out=out)
    base.update(kw)
    return EvalConfig(**base)


def _outcome(out: Path) -> list[tuple]:
    """What a run decided, per (arm, chain): everything but timings."""
    recs = []
    for path in sorted(out.glob("chains*.jsonl")):
        for line in path.read_text().splitlines():
            r = json.loads(line)
            recs.append(
                (r["arm"], r["chain"], r["completed"], tuple(r["steps"]), r["error"], r["policy_seed"])
            )
    return sorted(recs)


def test_results_do_not_depend_on_workers(tmp_path: Path) -> None:
    r1 = run_eval(_cfg(tmp_path / "w1", workers=1, chains=8))
    r0 = run_eval(_cfg(tmp_path / "w0", workers=0, chains=8))
    r2 = run_eval(_cfg(tmp_path / "w2", workers=2, chains=8))
    assert _outcome(tmp_path / "w1") == _outcome(tmp_path / "w2") == _outcome(tmp_path / "w0")
    assert r1.report["calvin_results"] == r2.report["calvin_results"] == r0.report["calvin_results"]
    lens = [c for *_, c, _, _, _ in [(o[0], o[1], o[2], o[3], o[4], o[5]) for o in _outcome(tmp_path / "w2")]]
    assert len(set(lens)) > 1, "the fake env should give varied chain lengths, or this test proves nothing"
    assert (tmp_path / "w2" / "results.md").read_text().startswith("> **Not comparable")


def test_resume_after_kill_gives_the_uninterrupted_result(tmp_path: Path) -> None:
    full = run_eval(_cfg(tmp_path / "full", chains=12, ep_len=10))
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": f"{TESTS}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [sys.executable, "-c", "from gevrm_cli.cli.app import main; main()", "eval", "--policy", SLOW, "--env", FAKE_ENV, "--chains", "12",
           "--ep-len", "10", "--static-size", "16", "--out", str(out), "--json"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    jsonl = out / "chains.jsonl"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if jsonl.exists() and len(jsonl.read_text().splitlines()) >= 3:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(jsonl.read_text().splitlines())
    assert 3 <= done_before < 12, "the kill should land mid-run"
    with pytest.raises(ConfigError, match="--resume"):
        run_eval(_cfg(out, chains=12, ep_len=10))
    resumed = run_eval(_cfg(out, chains=12, ep_len=10, resume=True))
    assert resumed.reused >= 3 and resumed.ran == 12 - resumed.reused
    assert _outcome(out) == _outcome(tmp_path / "full")
    assert resumed.report["calvin_results"] == full.report["calvin_results"]
    # A resume with a different result-affecting setting is refused, naming the field.
    with pytest.raises(ConfigError, match="ep_len"):
        run_eval(_cfg(out, chains=12, ep_len=11, resume=True))


def test_two_rank_sharding_matches_a_single_process(tmp_path: Path) -> None:
    single = run_eval(_cfg(tmp_path / "single", chains=7))
    out = tmp_path / "sharded"
    code = (
        "import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]);"
        "from gevrm_cli.evaluation.runner import EvalConfig, run_eval;"
        f"r = run_eval(EvalConfig(policy={SLOW!r}, env={FAKE_ENV!r}, chains=7, ep_len=6, static_size=16,"
        f" out=Path({str(out)!r}), shard_wait_s=60)); print(r.complete)"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(TESTS)],
            env={**os.environ, "RANK": str(r), "WORLD_SIZE": "2"},
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for r in (1, 0)
    ]
    outs = [p.communicate(timeout=60)[0].strip().splitlines()[-1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0] and outs == ["False", "True"]
    assert {p.name for p in out.glob("chains*.jsonl")} == {"chains.rank0.jsonl", "chains.rank1.jsonl"}
    merged = json.loads((out / "results.json").read_text())
    assert merged["calvin_results"] == json.loads(json.dumps(single.report["calvin_results"]))
    assert merged["meta"]["chain_indices"] == list(range(7))


def test_policy_exception_is_a_failed_chain_with_its_error(tmp_path: Path) -> None:
    r = run_eval(_cfg(tmp_path, policy="evaluation.evalfakes:ExplodingPolicy", chains=3))
    s = r.report["arms"]["clean"]
    assert s["n"] == 3 and s["errors"] == 3 and s["avg_len"] == 0.0
    assert r.errors == ["RuntimeError: boom at step 4"]
    rec = json.loads((tmp_path / "chains.jsonl").read_text().splitlines()[0])
    assert rec["error"] == "RuntimeError: boom at step 4" and rec["completed"] == 0


def test_paired_arms_share_chains_and_policy_seeds(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, perturb="all", chains=2, ep_len=3)
    assert cfg.arms() == ["clean", "shift", "rotation", "color", "occlusion", "noise"]
    assert _cfg(tmp_path, perturb="noise,rotation", paired=True).arms() == ["clean", "rotation", "noise"]
    assert _cfg(tmp_path, perturb="rotation").arms() == ["rotation"]
    with pytest.raises(ConfigError, match="perturb"):
        _cfg(tmp_path, perturb="blur")
    assert seed_for(0, 3) == seed_for(0, 3) != seed_for(0, 4) != seed_for(1, 3)
    assert seed_for(0, 3, "rotation") != seed_for(0, 3, "noise")


def test_bad_policy_names_are_one_line_errors(tmp_path: Path) -> None:
    from gevrm_cli.evaluation.policy_loader import load_policy

    with pytest.raises(ConfigError, match="unknown policy"):
        load_policy("nope")
    with pytest.raises(ConfigError, match="cannot import module"):
        load_policy("no_such_module_xyz:Policy")
    with pytest.raises(ConfigError, match="has no class"):
        load_policy("evaluation.evalfakes:Missing")
    with pytest.raises(ConfigError, match="no reset"):
        load_policy("evaluation.evalfakes:FakeEnv")


def test_every_policy_set_path_is_applied_or_refused(tmp_path):
    """`--set policy.x` under a policy that takes no settings, or an unknown gevrm setting, is refused."""
    from gevrm_cli.config import load_config
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.evaluation.config import policy_block

    def cfg(*sets: str, **fixed):
        return load_config(EvalConfig, None, list(sets), normalize=policy_block, out=tmp_path, **fixed)

    with pytest.raises(ConfigError, match="policy.nonsense.*'random' takes no settings"):
        cfg("policy.nonsense=1", policy="random")
    with pytest.raises(ConfigError, match="policy.nonsense.*unknown gevrm setting"):
        cfg("policy.nonsense=1", policy="gevrm")
    with pytest.raises(ConfigError, match="seed.x.*seed is not a section"):
        cfg("seed.x=1", policy="random", seed=0)
    with pytest.raises(ConfigError, match="chains.*chains is not a section"):
        cfg("chains.x=1", policy="random")
    with pytest.raises(ConfigError, match="action_chunk.*policy.action_chunk says 4"):
        cfg("policy.action_chunk=4", policy="gevrm", action_chunk=2)
    recipe = tmp_path / "eval.yaml"
    recipe.write_text("policy: {name: gevrm, checkpoint: ck, goals: oracle, replan_every: 5}\nchains: 3\n")
    c = load_config(EvalConfig, recipe, ["policy.replan_every=10"], normalize=policy_block, out=tmp_path)
    assert (c.policy, c.checkpoint, c.policy_options) == (
        "gevrm",
        "ck",
        {"goals": "oracle", "replan_every": 10},
    )
    assert load_config(EvalConfig, recipe, None, normalize=policy_block, policy="gevrm").chains == 3


def test_resume_with_other_policy_settings_is_refused(tmp_path):
    """policy.* settings change the records: a --resume that changes one names it."""
    from gevrm_cli.config import to_dict
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.evaluation.store import ChainStore, config_key

    base = dict(policy="gevrm", checkpoint="ck", out=tmp_path, chains=2)
    a = EvalConfig(**base, policy_options={"replan_every": 10})
    b = EvalConfig(**base, policy_options={"replan_every": 20}, resume=True)
    assert config_key(a) != config_key(b)
    assert config_key(EvalConfig(**base)) != config_key(a)
    with pytest.raises(ConfigError, match="policy_options.*differs from the run"):
        ChainStore(tmp_path, rank=0, world=1)._check_resume(b, json.loads(json.dumps(to_dict(a))))
