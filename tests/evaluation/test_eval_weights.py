"""Results identify the weights a gevrm YAML runs, and --resume refuses retrained weights at the same paths."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gevrm_cli.errors import ConfigError
from gevrm_cli.evaluation.runner import EvalConfig, run_eval

POLICY = "evaluation.evalfakes:CheckpointRandomPolicy"
FAKE_ENV = "evaluation.evalfakes:make_env"


def _save(run: Path, value: float) -> Path:
    last = run / "checkpoints" / "last"
    last.mkdir(parents=True, exist_ok=True)
    save_file({"w": torch.full((3,), value)}, str(last / "model.safetensors"))
    (last / "config.json").write_text("{}")
    return last / "model.safetensors"


def _cfg(out: Path, yaml: Path, **kw) -> EvalConfig:
    base = dict(
        policy=POLICY, env=FAKE_ENV, checkpoint=str(yaml), chains=2, ep_len=4, static_size=16, out=out
    )
    return EvalConfig(**{**base, **kw})


def test_results_hash_both_models_and_resume_refuses_retrained_weights(tmp_path: Path) -> None:
    policy, planner = _save(tmp_path / "policy", 0.0), _save(tmp_path / "planner", 1.0)
    yaml = tmp_path / "gevrm.yaml"
    yaml.write_text("checkpoint: policy\nplanner: planner\ngoals: planner\n")  # relative to the YAML
    out = tmp_path / "eval"
    run_eval(_cfg(out, yaml))
    weights = json.loads((out / "results.json").read_text())["meta"]["policy"]["weights"]
    assert weights["policy"]["path"] == str(policy.resolve())
    assert weights["planner"]["path"] == str(planner.resolve())
    assert (
        len(weights["policy"]["sha256"]) == 64 and weights["policy"]["sha256"] != weights["planner"]["sha256"]
    )
    run_eval(_cfg(out, yaml, chains=3, resume=True))  # same weights: resumes

    _save(tmp_path / "policy", 2.0)  # retrained policy, same path, same YAML bytes
    with pytest.raises(ConfigError, match="weights differ from those of the run"):
        run_eval(_cfg(out, yaml, chains=4, resume=True))
    _save(tmp_path / "policy", 0.0)
    _save(tmp_path / "planner", 3.0)  # a retrained planner alone is caught too
    with pytest.raises(ConfigError, match="retrained"):
        run_eval(_cfg(out, yaml, chains=4, resume=True))


def test_records_of_other_weights_are_never_reused(tmp_path: Path) -> None:
    from gevrm_cli.evaluation.store import config_key

    _save(tmp_path / "policy", 0.0)
    yaml = tmp_path / "oracle.yaml"
    yaml.write_text("checkpoint: policy\ngoals: oracle\n")  # no planner runs: not keyed on one beside it
    before = config_key(_cfg(tmp_path / "e", yaml))
    _save(tmp_path / "planner", 5.0)
    assert config_key(_cfg(tmp_path / "e", yaml)) == before
    _save(tmp_path / "policy", 4.0)
    assert config_key(_cfg(tmp_path / "e", yaml)) != before


def test_results_state_the_plan_in_pixel_and_latent_frames() -> None:
    from types import SimpleNamespace

    from gevrm_cli.evaluation.policy_loader import policy_identity
    from gevrm_cli.models.planner import PlannerConfig

    cfg = SimpleNamespace(goal_frames=34, condition_frames=5, replan_every=20, goal_offset=0, goals="planner")
    policy = SimpleNamespace(config=cfg, planner=SimpleNamespace(cfg=PlannerConfig.tiny()))
    rec = policy_identity(policy, "gevrm", None)["algorithm1"]
    assert (rec["frames_unit"], rec["latents_unit"], rec["replan_unit"]) == (
        "pixel frames",
        "latent frames",
        "control steps",
    )
    assert (rec["condition_latents"], rec["goal_latents"]) == (2, 10) and rec["train_mask_rate"] >= 0.25
    cfg.condition_frames = 9  # 3 latents: never a training mask of the tiny planner
    assert (
        "3 latent frames" in policy_identity(policy, "gevrm", None)["algorithm1"]["planner_condition_error"]
    )
    assert "algorithm1" not in policy_identity(SimpleNamespace(), "random", None)
