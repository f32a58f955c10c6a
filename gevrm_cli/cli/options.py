"""Shared option types, so every command spells an option the same way with the same help."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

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
