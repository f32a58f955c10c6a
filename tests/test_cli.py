"""The root CLI: help lists every command, --version, one-line errors, --debug tracebacks."""

from __future__ import annotations

from pathlib import Path

import pytest

from gevrm_cli import __version__
from gevrm_cli.cli.app import app, run


def test_help_lists_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["--help"]) == 0
    text = capsys.readouterr().out
    for name in ("ingest", "info"):
        assert name in text
    names = {c.name for c in app.registered_commands} | {g.name for g in app.registered_groups}
    for cmd in app.registered_commands:
        assert (cmd.help or (cmd.callback.__doc__ or "")).strip(), f"{cmd.name} has no help"
    assert {"ingest", "info"} <= names


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"gevrm {__version__}"


def test_user_error_one_line_and_debug_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "not_ours.h5"
    bad.write_bytes(b"hello")
    assert run(["info", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {bad}: not a readable HDF5 file")
    assert run(["--debug", "info", str(bad)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_usage_error_exit_2() -> None:
    assert run(["info"]) == 2
    assert run(["no-such-command"]) == 2


def _command_paths() -> list[list[str]]:
    """Every command and subcommand, as argv prefixes."""
    import typer.main

    paths: list[list[str]] = []

    def walk(cmd: object, prefix: list[str]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, [*prefix, name])
        else:
            paths.append(prefix)

    walk(typer.main.get_command(app), [])
    return paths


def test_help_renders_flags_as_flags(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "120")
    paths = _command_paths()
    assert ["info"] in paths and ["ingest", "calvin"] in paths and len(paths) > 15
    for argv in paths:
        assert run([*argv, "--help"]) == 0, argv
        text = capsys.readouterr().out
        assert "<bool>" not in text, f"gevrm {' '.join(argv)} --help shows a flag as taking a value"
    assert run(["ingest", "calvin", "--help"]) == 0
    text = capsys.readouterr().out
    lines = {ln.split()[1]: ln for ln in text.splitlines() if ln.startswith("│") and len(ln.split()) > 2}
    assert "<int" in lines["--workers"]  # options that take a value still say what value
    assert "<" not in lines["--depth"].split("Also")[0]  # a flag is just its name and its help


def test_info_stats_fit_80_columns(
    calvin_h5: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    assert run(["info", str(calvin_h5)]) == 0
    text = capsys.readouterr().out
    table = text[text.index("per-key statistics") :].split("\n\n")[0].splitlines()
    rows = [
        ln
        for ln in table
        if ln.strip().startswith(("actions", "rel_actions", "robot_obs", "scene_obs", "cameras/"))
    ]
    assert len(rows) == 6 and all(len(ln) <= 80 for ln in table)  # one unwrapped row per key
    assert "-1" in rows[0] and "…" in rows[0]  # min, and the range of the 7 means
    assert run(["info", str(calvin_h5), "--stats", "full"]) == 0
    text = capsys.readouterr().out
    table = text[text.index("per-dimension statistics") :].split("\n\n")[0].splitlines()
    assert sum(ln.strip().startswith("scene_obs[") for ln in table) == 24
    assert all(len(ln) <= 80 for ln in table)
    assert run(["info", str(calvin_h5), "--stats", "none"]) == 0
    assert "statistics" not in capsys.readouterr().out
    assert run(["info", str(calvin_h5), "--stats", "some"]) == 2
