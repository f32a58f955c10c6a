"""One source per option: `gevrm eval`'s help is EvalConfig's field docs, and a recipe's values survive
the options a user did not type."""

from __future__ import annotations

import dataclasses
import inspect
import json
import typing
from pathlib import Path

import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.cli.eval import eval_cmd
from gevrm_cli.cli.fieldhelp import field_docs
from gevrm_cli.evaluation.config import EvalConfig

# CLI parameter -> EvalConfig field, where the names differ; perturb_cameras takes static/gripper/both
# and becomes the field's tuple of image keys, so it documents that translation itself.
RENAMED = {"video": "video_dir", "out_dir": "out"}
CLI_ONLY = {"perturb_cameras", "rerun", "rerun_serve", "rerun_save", "recipe", "overrides", "as_json"}


def _options() -> dict[str, typing.Any]:
    hints = typing.get_type_hints(eval_cmd, include_extras=True)
    out = {}
    for name, param in inspect.signature(eval_cmd).parameters.items():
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
