"""A command's primary input file is positional; the older ``--option`` spelling stays as a hidden alias.

Survey (issue 25). Positional already: info PATH, convert SRC, ingest calvin|bridge|teleop|lerobot SRC,
export lerobot SRC, metrics GENERATED, embed CHECKPOINT, viz dataset DATA, viz goals GENERATED,
viz perturb SOURCE. Made positional: train vae|planner|policy DATA (was --data), encode VAE (--vae),
generate PLANNER (--planner), viz tsne EMBEDDINGS... (--embeddings; tests/viz/test_viz_tsne.py).
No input file: demo, collect, doctor; eval and serve take a policy spec (a name, module or URL).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import pytest

from gevrm_cli.cli.app import run
from gevrm_cli.config import to_dict


class _Result:
    """What a training or generate stage returns, as far as the CLI reads it."""

    def summary(self) -> dict[str, Any]:
        return {}


def capture_run(monkeypatch: pytest.MonkeyPatch, module: str, func: str, result: Any = None) -> list[Any]:
    """Replace the stage ``module.func`` the command calls by one that records the config it gets."""
    seen: list[Any] = []

    def fake(cfg: Any, progress: Any = None) -> Any:
        seen.append(cfg)
        return _Result() if result is None else result

    monkeypatch.setattr(importlib.import_module(module), func, fake)
    return seen


# command argv, the old option, the other arguments, the stage called, what it returns (None: a _Result)
CASES: dict[str, tuple[list[str], str, list[str], str, str, Any]] = {
    "encode": (["encode"], "--vae", ["--data", "d.h5", "--out", "{tmp}/l.h5"], "gevrm_cli.train.encode", "encode_latents", {}),
    "generate": (["generate"], "--planner", ["--data", "d.h5", "--out", "{tmp}/g.h5"], "gevrm_cli.train.generate", "generate_goals", None),
    "train vae": (["train", "vae"], "--data", ["--out", "{tmp}/run"], "gevrm_cli.train.vae", "train_vae", None),
    "train planner": (["train", "planner"], "--data", ["--out", "{tmp}/run"], "gevrm_cli.train.planner", "train_planner", None),
    "train policy": (["train", "policy"], "--data", ["--out", "{tmp}/run"], "gevrm_cli.train.policy", "train_policy", None),
}  # fmt: skip


@pytest.mark.parametrize("name", list(CASES))
def test_positional_and_old_option_give_the_same_run(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, flag, rest, module, func, result = CASES[name]
    rest = [a.format(tmp=tmp_path) for a in rest]
    seen = capture_run(monkeypatch, module, func, result)
    value = str(tmp_path / "input")
    assert run([*argv, value, *rest]) == 0
    assert run([*argv, *rest, flag, value]) == 0
    assert len(seen) == 2 and to_dict(seen[0]) == to_dict(seen[1])
    capsys.readouterr()

    assert run([*argv, value, flag, value, *rest]) == 2  # both spellings: one line, no silent pick
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and flag in err and "give it once" in err and len(seen) == 2


@pytest.mark.parametrize("name", [*CASES, "viz tsne"])
def test_old_option_is_hidden_from_help(
    name: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("COLUMNS", "120")
    argv, flag = (["viz", "tsne"], "--embeddings") if name == "viz tsne" else CASES[name][:2]
    assert run([*argv, "--help"]) == 0
    text = capsys.readouterr().out
    rows = {ln.split()[1] for ln in text.splitlines() if ln.startswith("│") and len(ln.split()) > 2}
    assert flag not in rows and "Arguments" in text


def test_a_missing_required_input_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, name in ((["encode", "--data", "d.h5"], "VAE"), (["generate", "--data", "d.h5"], "PLANNER")):
        assert run(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith(f"error: {name}=None: missing input")
