"""Shared option types, so every command spells an option the same way with the same help."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

RecipeOpt = Annotated[Optional[Path], typer.Option("--recipe", "-r", help="YAML recipe (see recipes/).")]
SetOpt = Annotated[
    Optional[list[str]],
    typer.Option("--set", "-s", help="Override a recipe value, e.g. --set optim.lr=1e-4 (repeatable)."),
]
DataArg = Annotated[
    Path, typer.Argument(help="A gevrm HDF5 dataset (from `gevrm ingest` or `gevrm collect --hdf5`).")
]
DataOpt = Annotated[Path, typer.Option("--data", help="A gevrm HDF5 dataset.")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output file or folder.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed.")]
DeviceOpt = Annotated[str, typer.Option("--device", help="torch device: cpu, cuda, cuda:1, auto.")]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print the result as JSON on stdout (no progress bars).")
]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run in the same output.")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace an existing output.")]
WorkersOpt = Annotated[
    int, typer.Option("--workers", "-j", min=0, help="Worker processes (0 = in this process).")
]


def positional(value: Any, alias: Any, name: str, flag: str) -> Any:
    """A command's primary input: the positional ``name`` or, from older scripts, its hidden ``flag``.

    Giving both is one ConfigError line (exit 2) rather than a silent pick; a list input counts as
    given when non-empty. Returns whichever was given, or None."""
    from gevrm_cli.errors import ConfigError

    given = [v for v in (value, alias) if v is not None and v != [] and v != ()]
    if len(given) == 2:
        raise ConfigError(flag, _text(alias), f"repeats the {name} argument ({_text(value)}): give it once")
    return given[0] if given else None


def required_input(value: Any, name: str, usage: str) -> Any:
    """``value`` from :func:`positional`, or the one-line error Click would give for a missing argument."""
    from gevrm_cli.errors import ConfigError

    if value is None:
        raise ConfigError(name, None, f"missing input: {usage}")
    return value


def _text(value: Any) -> str | list[str]:
    return [str(v) for v in value] if isinstance(value, (list, tuple)) else str(value)
