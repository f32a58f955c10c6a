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
