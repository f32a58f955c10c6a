"""`gevrm train vae|planner` through the CLI: tiny budgets, resume, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

from gevrm_cli.cli.app import run

SMALL = [
    "--set",
    "clips.frames=5",
    "--set",
    "clips.size=32",
    "--set",
    "train.batch_size=2",
    "--device",
    "cpu",
]


def test_train_vae_then_planner_cli(tiny_h5: Path, tmp_path: Path, capsys) -> None:
    vae = tmp_path / "vae"
    base = ["train", "vae", str(tiny_h5), "--recipe", "recipes/minicalvin/vae.yaml", "--out", str(vae)]
    assert run([*base, *SMALL, "--steps", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 2 and summary["checkpoint"].endswith("00000002")
    assert (vae / "config.yaml").is_file() and (vae / "metrics.csv").is_file()
    assert run([*base, *SMALL, "--steps", "2"]) == 2  # existing run: asks for --resume/--overwrite
    assert "--resume" in capsys.readouterr().err

    planner = tmp_path / "planner"
    # DATA positional above, the older --data spelling (a hidden alias) here: both train
    pbase = ["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", "--data", str(tiny_h5)]
    pbase += ["--vae", str(vae), "--out", str(planner), *SMALL]
    pbase += ["--set", "planner.masks.condition_latents=[1]"]  # 5-frame clips are 2 latents: condition 1
    assert run([*pbase, "--steps", "2", "--json"]) == 0
    capsys.readouterr()
    assert run([*pbase, "--steps", "3", "--resume", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["start_step"] == 2 and summary["steps"] == 3
    stored = json.loads((planner / "checkpoints/last/config.json").read_text())
    assert stored["kind"] == "planner" and stored["step"] == 3 and stored["train"]["steps"] == 3


def test_train_cli_bad_input(tiny_h5: Path, tmp_path: Path, capsys) -> None:
    base = ["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", "--data", str(tiny_h5)]
    base += ["--out", str(tmp_path / "p"), "--device", "cpu"]
    assert run([*base, "--set", "clips.frames=6"]) == 2
    assert "nearest legal count is 5" in capsys.readouterr().err
    assert run([*base, "--set", "train.lr=-1"]) == 2
    assert "train.lr" in capsys.readouterr().err
    assert run([*base, "--vae", str(tmp_path / "nope")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert run([*base, "--resume"]) == 2
    assert "no checkpoints/last" in capsys.readouterr().err
