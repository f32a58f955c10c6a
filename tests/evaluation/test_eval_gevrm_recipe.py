"""`gevrm eval` of gevrm from an eval recipe's `policy:` block: an agent YAML as --checkpoint still runs the
same chains with one deprecation line, and planner settings under non-planner goals exit 2 in one line."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from gevrm_cli.checkpoint import save_checkpoint
from gevrm_cli.cli.app import run
from gevrm_cli.config import to_dict
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.utils import one_torch_thread

FAKE_ENV = "evaluation.evalfakes:make_env"
COMMON = ["--env", FAKE_ENV, "--chains", "2", "--ep-len", "6", "--static-size", "16", "--device", "cpu"]


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    with one_torch_thread():
        yield


def _state_policy(root: Path) -> Path:
    """A tiny privileged-state policy checkpoint: it needs no goal images, so the fake env runs it."""
    torch.manual_seed(0)
    cfg = PolicyModelConfig(
        kind="state", encoder=ResNetConfig(depths=(1,), base_width=8), image_size=16, lowdim=["robot_obs"],
        score=ScoreNetConfig(hidden_dim=16, num_blocks=1),
    )  # fmt: skip
    model = build_policy_model(cfg)
    return save_checkpoint(root, 1, model.state_dict(), {"kind": "policy", "model": to_dict(model.config)})


def _chains(out: Path) -> list[tuple]:
    recs = [json.loads(x) for x in (out / "chains.jsonl").read_text().splitlines()]
    return sorted((r["arm"], r["chain"], r["steps"], r["completed"], r["error"]) for r in recs)


def test_agent_yaml_checkpoint_warns_once_and_runs_as_its_policy_block(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _state_policy(tmp_path / "policy" / "checkpoints")
    agent = tmp_path / "agent.yaml"
    agent.write_text(f"checkpoint: {folder.relative_to(tmp_path)}\ngoals: oracle\nreplan_every: 5\n")
    recipe = tmp_path / "eval.yaml"
    recipe.write_text(f"policy:\n  name: gevrm\n  checkpoint: {folder}\n  replan_every: 5\n")
    lockstep = ["--envs-per-worker", "2", "--json"]  # two envs in one process: still one line

    assert run(["eval", "--policy", "gevrm", "--checkpoint", str(agent), *COMMON, *lockstep,
                "--out", str(tmp_path / "old")]) == 0  # fmt: skip
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "deprecated" in ln]
    assert len(lines) == 1, err
    for part in (str(agent), "policy: block", "gevrm eval --recipe", "--set policy."):
        assert part in lines[0], err

    assert run(["eval", "--recipe", str(recipe), *COMMON, *lockstep, "--out", str(tmp_path / "new")]) == 0
    assert "deprecated" not in capsys.readouterr().err
    assert _chains(tmp_path / "old") == _chains(tmp_path / "new")
    old, new = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("old", "new"))
    assert old["arms"] == new["arms"]
    assert old["meta"]["policy"]["weights"] == new["meta"]["policy"]["weights"]  # the same weights ran


def test_the_policy_loader_itself_prints_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The notice is the CLI's, once per run: workers and lockstep envs load the YAML silently."""
    from gevrm_cli.evaluation.policy_loader import agent_yaml_notice, load_policy

    folder = _state_policy(tmp_path / "checkpoints")
    agent = tmp_path / "agent.yaml"
    agent.write_text(f"checkpoint: {folder}\ngoals: oracle\n")
    load_policy("gevrm", str(agent))
    assert capsys.readouterr().err == ""
    assert agent_yaml_notice(str(folder)) is None and str(agent) in (agent_yaml_notice(str(agent)) or "")


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--set", "policy.planner=runs/planner", "--set", "policy.cfg_scale=3"], "planner, cfg_scale"),
        (["--set", "policy.goals=oracle", "--set", "policy.text_dtype=bf16"], "text_dtype"),
    ],
)
def test_planner_settings_under_oracle_goals_exit_2_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], named: str
) -> None:
    folder = _state_policy(tmp_path / "checkpoints")
    out = tmp_path / "eval"
    argv = ["eval", "--policy", "gevrm", "--checkpoint", str(folder), *args, *COMMON, "--out", str(out)]
    assert run(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:"), err
    assert named in err and "apply only to goals: planner" in err and "Traceback" not in err
    assert not out.exists()  # refused before the output folder is touched


def test_an_agent_yaml_with_planner_settings_under_oracle_goals_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _state_policy(tmp_path / "checkpoints")
    agent = tmp_path / "agent.yaml"
    agent.write_text(f"checkpoint: {folder}\ngoals: oracle\nplanner_steps: 10\n")
    argv = ["eval", "--policy", "gevrm", "--checkpoint", str(agent), *COMMON, "--out", str(tmp_path / "e")]
    assert run(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "planner_steps" in err and str(agent) in err, err


def test_planner_only_fields_are_refused_unless_goals_are_planner() -> None:
    GevrmPolicyConfig(goals="planner", planner="p", planner_steps=10, cfg_scale=7.0, text_dtype="bf16")
    GevrmPolicyConfig(goals="oracle", text_device="auto", text_dtype="auto")  # the defaults are not "set"
    for field, value in (("planner", "p"), ("t5_path", "t5"), ("text_cache", "c.safetensors"),
                         ("text_device", "cpu"), ("text_dtype", "fp32"), ("planner_steps", 10),
                         ("cfg_scale", 7.0)):  # fmt: skip
        with pytest.raises(ValueError, match=rf"oracle \({field}\): they apply only to goals: planner"):
            GevrmPolicyConfig(goals="oracle", **{field: value})


def test_a_policy_block_planner_is_keyed_and_recorded(tmp_path: Path) -> None:
    """With the folder form, the planner named in `policy:` is hashed as an agent YAML's was."""
    from gevrm_cli.evaluation.policy_loader import checkpoint_weights
    from gevrm_cli.evaluation.store import config_key

    folder = _state_policy(tmp_path / "policy" / "checkpoints")

    def planner(seed: int) -> Path:
        torch.manual_seed(seed)
        stored = {"kind": "planner", "planner": to_dict(PlannerConfig.tiny()), "clips": {"size": 16}}
        return save_checkpoint(tmp_path / "planner", 1, Planner(PlannerConfig.tiny()).state_dict(), stored)

    path = planner(0)
    opts = {"goals": "planner", "planner": str(path)}
    cfg = EvalConfig(policy="gevrm", checkpoint=str(folder), policy_options=opts, device="cpu", out=tmp_path)
    assert set(checkpoint_weights(cfg.checkpoint, cfg.policy_options) or {}) == {"policy", "planner"}
    before = config_key(cfg)
    planner(1)  # retrained at the same path
    assert config_key(cfg) != before
    oracle = EvalConfig(policy="gevrm", checkpoint=str(folder), device="cpu", out=tmp_path)
    assert set(checkpoint_weights(oracle.checkpoint, oracle.policy_options) or {}) == {"policy"}
    # goals through a VAE: its weights decide what the policy sees, so they are keyed too
    seen = {"goals": "oracle", "oracle_vae": str(path)}
    through = EvalConfig(
        policy="gevrm", checkpoint=str(folder), policy_options=seen, device="cpu", out=tmp_path
    )
    assert set(checkpoint_weights(through.checkpoint, through.policy_options) or {}) == {
        "policy",
        "oracle_vae",
    }
    before = config_key(through)
    planner(2)
    assert config_key(through) != before
