"""The record store: config keys (weights, chain source), torn lines, resume refusals; the Worker's lifecycle."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import pytest

from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation import arms as arms_mod
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.evaluation.store import RESULT_FIELDS, ChainStore, chain_source, config_key
from gevrm_cli.evaluation.worker import Worker

FAKE_ENV = "evaluation.evalfakes:make_env"


def _cfg(out: Path, **kw) -> EvalConfig:
    base = dict(policy="evaluation.evalfakes:SlowRandomPolicy", env=FAKE_ENV, chains=3, ep_len=4, out=out)
    return EvalConfig(**{**base, **kw})


def test_key_is_that_of_earlier_runs_on_calvins_1000_and_names_another_chain_list(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    d = to_dict(cfg)
    earlier = {k: d[k] for k in RESULT_FIELDS} | arms_mod.key_extras(cfg.arms()) | {"weights": None}
    assert config_key(cfg) == hashlib.sha256(json.dumps(earlier, sort_keys=True).encode()).hexdigest()[:16]
    # Any count up to 1000 and --chain-ids index CALVIN's 1000: records are shared between them.
    assert config_key(_cfg(tmp_path, chains=1000)) == config_key(cfg)
    assert config_key(_cfg(tmp_path, chain_ids="5,900-901")) == config_key(cfg)
    # Above 1000 the chains come from get_sequences(N): chain 0 is another chain, never reused.
    assert chain_source(to_dict(_cfg(tmp_path, chains=1001))) == "get_sequences(1001)"
    assert config_key(_cfg(tmp_path, chains=1001)) != config_key(cfg)
    assert config_key(_cfg(tmp_path, chains=1001)) != config_key(_cfg(tmp_path, chains=1002))
    assert config_key(_cfg(tmp_path, seed=1)) != config_key(cfg)


def test_resume_refuses_another_chain_list_and_repairs_a_torn_line(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    store = ChainStore(tmp_path)
    store.prepare(cfg)
    store.save_config(cfg)
    key = config_key(cfg)
    store.append({"arm": "clean", "chain": 0, "completed": 2, "config_key": key})
    store.append({"arm": "clean", "chain": 1, "completed": 5, "config_key": "another-run"})
    with open(store.path, "a") as f:
        f.write('{"arm": "clean", "chain": 2, "compl')  # killed mid-write
    with pytest.raises(ConfigError, match="--resume"):
        store.prepare(cfg)
    with pytest.raises(ConfigError, match=r"get_sequences\(1001\).*get_sequences\(1000\)"):
        store.prepare(_cfg(tmp_path, chains=1001, resume=True))
    with pytest.raises(ConfigError, match="ep_len"):
        store.prepare(_cfg(tmp_path, ep_len=5, resume=True))
    store.prepare(_cfg(tmp_path, chains=7, resume=True))  # more chains of the same list: fine
    lines = store.path.read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(x) for x in lines)
    assert list(store.load(key)) == [("clean", 0)]
    store.prepare(_cfg(tmp_path, overwrite=True))
    assert not store.path.exists() and not store.saved_config.exists()


def test_worker_keeps_its_env_rebuilds_after_a_failure_and_pickles_as_its_config(tmp_path: Path) -> None:
    worker = Worker(_cfg(tmp_path), key="k")
    rec = worker.run("clean", 0)
    env = worker.env
    assert rec["error"] is None and rec["config_key"] == "k" and env is not None
    worker.run("clean", 1)
    assert worker.env is env  # built once per process, reused across units
    clone = pickle.loads(pickle.dumps(worker))  # what a pool process receives
    assert clone.env is None and clone.policy is None and clone.key == "k" and clone.cfg == worker.cfg
    assert clone.run("clean", 1)["completed"] == worker.run("clean", 1)["completed"]
    worker.close()
    assert worker.env is None and worker.policy is None

    failing = Worker(_cfg(tmp_path, policy="evaluation.evalfakes:ExplodingPolicy"), key="k")
    rec = failing.run("clean", 0)
    assert rec["error"] == "RuntimeError: boom at step 4"
    assert failing.env is None and failing.policy is None  # rebuilt for the next unit
