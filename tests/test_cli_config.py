"""One source per option: `gevrm eval`'s and `gevrm train`'s help is their config's field docs, and a
recipe's values survive the options a user did not type."""

from __future__ import annotations

import dataclasses
import inspect
import json
import typing
from pathlib import Path

import pytest
import yaml
from test_cli_inputs import capture_run

from gevrm_cli.cli import train as train_cli
from gevrm_cli.cli.app import run
from gevrm_cli.cli.eval import eval_cmd
from gevrm_cli.cli.fieldhelp import field_docs
from gevrm_cli.config import load_config, to_dict
from gevrm_cli.evaluation.config import EvalConfig
from gevrm_cli.train.config import TrainConfig

# CLI parameter -> EvalConfig field, where the names differ; perturb_cameras takes static/gripper/both
# and becomes the field's tuple of image keys, so it documents that translation itself.
RENAMED = {"video": "video_dir", "out_dir": "out"}
CLI_ONLY = {"perturb_cameras", "rerun", "rerun_serve", "rerun_save", "recipe", "overrides", "as_json"}


def _options(cmd: typing.Callable[..., None] = eval_cmd) -> dict[str, typing.Any]:
    hints = typing.get_type_hints(cmd, include_extras=True)
    out = {}
    for name, param in inspect.signature(cmd).parameters.items():
        info = [m for m in typing.get_args(hints[name])[1:] if hasattr(m, "help")]
        out[name] = (info[0], param.default)
    return out


def test_eval_option_help_is_the_config_field_doc() -> None:
    docs = field_docs(EvalConfig)
    fields = {f.name for f in dataclasses.fields(EvalConfig)}
    for name, (info, default) in _options().items():
        if name in CLI_ONLY:
            continue
        field = RENAMED.get(name, name)
        assert field in fields, f"--{name} maps to no EvalConfig field"
        assert info.help == docs[field], f"--{name}'s help is not EvalConfig.{field}'s doc"
        assert default in (None, False), f"--{name} defaults to {default!r}: it would override a recipe"


def test_a_recipe_value_survives_untyped_options_and_no_paired_turns_it_off(tmp_path: Path) -> None:
    recipe = tmp_path / "eval.yaml"
    out = tmp_path / "ev"
    recipe.write_text(f"policy: random\nchains: 1\nseed: 3\npaired: true\nstatic_size: 0\nout: {out}\n")
    assert run(["eval", "--recipe", str(recipe), "--perturb", "noise", "--no-paired", "--json"]) == 0
    saved = json.loads((out / "eval_config.json").read_text())
    saved = saved.get("config", saved)
    assert (saved["seed"], saved["paired"], saved["chains"]) == (3, False, 1)


@pytest.mark.parametrize(
    "argv", [["--policy", "random", "--set", "policy.nonsense=1"], ["--set", "chains.x=2"]]
)
def test_a_set_path_that_cannot_apply_exits_2(argv: list[str], tmp_path: Path, capsys) -> None:
    assert run(["eval", *argv, "--out", str(tmp_path / "e")]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0  # one line


# `gevrm train STAGE`: its module, config class and entry point; options named like their field, except
# these (the `train:` section's fields are TrainConfig's). data_opt is DATA's hidden old spelling.
TRAIN_STAGES = {
    "vae": ("gevrm_cli.train.vae", "VAETrainConfig", "train_vae"),
    "planner": ("gevrm_cli.train.planner", "PlannerTrainConfig", "train_planner"),
    "policy": ("gevrm_cli.train.policy", "PolicyTrainConfig", "train_policy"),
}
TRAIN_RENAMED = {"vae_ckpt": "vae"}
TRAIN_SECTION = {"out_dir": "out", "steps": "steps", "seed": "seed", "device": "device"}
TRAIN_SECTION |= {"resume": "resume", "overwrite": "overwrite"}
TRAIN_CLI_ONLY = {"data_opt", "recipe", "overrides", "dry_run", "gpus", "as_json"}


def _stage_class(stage: str) -> type:
    import importlib

    module, cls, _ = TRAIN_STAGES[stage]
    return getattr(importlib.import_module(module), cls)


@pytest.mark.parametrize("stage", list(TRAIN_STAGES))
def test_train_option_help_is_the_config_field_doc(stage: str) -> None:
    cls = _stage_class(stage)
    docs, train_docs = field_docs(cls), field_docs(TrainConfig)
    fields = {f.name for f in dataclasses.fields(cls)}
    mapped = 0
    for name, (info, default) in _options(getattr(train_cli, stage)).items():
        if name in TRAIN_CLI_ONLY:
            continue
        if name in TRAIN_SECTION:
            field, want = f"train.{TRAIN_SECTION[name]}", train_docs[TRAIN_SECTION[name]]
        else:
            field = TRAIN_RENAMED.get(name, name)
            assert field in fields, f"--{name} maps to no {cls.__name__} field"
            want = docs[field]
        assert info.help == want, f"{stage}: --{name}'s help is not {cls.__name__}.{field}'s doc"
        assert default in (None, False), f"{stage}: --{name} defaults to {default!r}, over a recipe"
        mapped += 1
    assert mapped >= 8  # DATA, --init, --out, --steps, --seed, --device, --resume, --overwrite at least


@pytest.mark.parametrize("stage", list(TRAIN_STAGES))
def test_train_recipe_values_survive_untyped_options(
    stage: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    module, _, func = TRAIN_STAGES[stage]
    seen = capture_run(monkeypatch, module, func)
    recipe, out = tmp_path / "r.yaml", tmp_path / "from_recipe"
    train = {"out": str(out), "steps": 7, "seed": 3, "device": "cpu", "resume": True}
    recipe.write_text(yaml.safe_dump({"data": "recipe.h5", "train": train}))
    assert run(["train", stage, "--recipe", str(recipe)]) == 0
    t = seen[-1].train
    assert seen[-1].data == "recipe.h5" and t.resume
    assert (t.out, t.steps, t.seed, t.device) == (str(out), 7, 3, "cpu")

    typed = tmp_path / "typed"
    argv = ["train", stage, "typed.h5", "--recipe", str(recipe), "--out", str(typed), "--steps", "9"]
    assert run([*argv, "--seed", "5", "--device", "cuda:1"]) == 0
    t = seen[-1].train
    assert (seen[-1].data, t.out, t.steps, t.seed, t.device) == ("typed.h5", str(typed), 9, 5, "cuda:1")

    monkeypatch.chdir(tmp_path)  # nothing says where: runs/<stage>, as before; --set train.out is kept
    assert run(["train", stage, "d.h5"]) == 0 and seen[-1].train.out == f"runs/{stage}"
    assert run(["train", stage, "d.h5", "--set", "train.out=elsewhere"]) == 0
    assert seen[-1].train.out == "elsewhere"


def test_train_policy_typed_run_is_unchanged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`gevrm train policy --recipe R --data D --out O --steps 10` resolves the config it always did."""
    from gevrm_cli.train.policy import PolicyTrainConfig

    seen = capture_run(monkeypatch, "gevrm_cli.train.policy", "train_policy")
    recipe, out = "recipes/minicalvin/policy.yaml", str(tmp_path / "o")
    assert run(["train", "policy", "--recipe", recipe, "--data", "D.h5", "--out", out, "--steps", "10"]) == 0
    old = load_config(PolicyTrainConfig, recipe, None, data="D.h5")  # the former code path, step by step
    old_train = dataclasses.replace(old.train, out=out, resume=False, overwrite=False, steps=10)
    assert to_dict(seen[-1]) == to_dict(dataclasses.replace(old, train=old_train))
