"""`gevrm info X.h5`: what a dataset holds; `--validate` checks every chunk and index."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from gevrm_cli.cli.console import err, human_bytes, kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt
from gevrm_cli.errors import DatasetFormatError


def _fmt(v: list[float] | None, n: int = 7) -> str:
    if not v:
        return ""
    s = ", ".join(f"{x:.3g}" for x in v[:n])
    return f"[{s}{', …' if len(v) > n else ''}]"


def info(
    path: Annotated[Path, typer.Argument(help="A gevrm HDF5 dataset.")],
    validate: Annotated[
        bool, typer.Option("--validate", help="Decode every chunk and check all indices.")
    ] = False,
    stats: Annotated[bool, typer.Option("--stats/--no-stats", help="Show per-key statistics.")] = True,
    as_json: JsonOpt = False,
) -> None:
    """Summarise a gevrm HDF5 dataset: episodes, frames, cameras, language windows, statistics.

    Examples:
        gevrm info calvin_d.h5
        gevrm info calvin_d.h5 --validate --json
    """
    from gevrm_cli.data.filters import describe as describe_filters
    from gevrm_cli.data.reader import open_dataset
    from gevrm_cli.data.summary import summarize
    from gevrm_cli.utils import to_json_text

    with open_dataset(path) as ds:
        s = summarize(ds)
        problems: list[str] | None = None
        if validate:
            from gevrm_cli.data.validate import validate as run_validate

            with progress("rows", enabled=not as_json) as p:
                problems = run_validate(ds, progress=p)
            s["validation"] = {"ok": not problems, "problems": problems}
    if as_json:
        print(to_json_text(s))
    else:
        rows = {
            "path": s["path"],
            "format": f"{s['format']} v{s['format_version']} (from {s['source_format']}, {s['fps']:g} fps)",
            "episodes": f"{s['episodes']} (length {s['episode_length'].get('min')}–{s['episode_length'].get('max')}, mean {s['episode_length'].get('mean', 0):.1f})",
            "frames": s["frames"],
            "language windows": f"{s['language_windows']} ({s['empty_instructions']} empty)",
            "scenes": ", ".join(f"{k or '?'}: {v}" for k, v in s["scenes"].items()),
            "cameras": ", ".join(
                f"{c} {i['height']}x{i['width']} {i['codec']}" for c, i in s["cameras"].items()
            )
            or "none",
            "size": f"{human_bytes(s['bytes'])} (raw {human_bytes(s['raw_bytes'])}, {s['compression_ratio']:.1f}x)",
            "filter plugins": describe_filters(s["filter_plugins"]),
            "created by": s["created_by"],
        }
        out.print(kv_table("dataset", rows))
        if stats and s["stats"]:
            t = Table(title="per-key statistics", title_justify="left")
            for col in ("key", "shape", "mean", "std", "min", "max", "q01", "q99"):
                t.add_column(col)
            for k, st in s["stats"].items():
                shape = s["keys"].get(k, "")
                t.add_row(
                    k,
                    str(shape),
                    _fmt(st.get("mean")),
                    _fmt(st.get("std")),
                    _fmt(st.get("min")),
                    _fmt(st.get("max")),
                    _fmt(st.get("q01")),
                    _fmt(st.get("q99")),
                )
            out.print(t)
        if s["windows_per_task"]:
            t = Table(title="language windows per task", title_justify="left")
            t.add_column("task")
            t.add_column("windows", justify="right")
            for k, v in s["windows_per_task"].items():
                t.add_row(k or "(none)", str(v))
            out.print(t)
        if problems is not None:
            if problems:
                for p in problems[:30]:
                    err.print(f"[red]invalid:[/red] {p}", highlight=False)
            else:
                err.print("[green]valid:[/green] every chunk decodes and the indices are consistent")
    if problems:
        raise DatasetFormatError(path, f"{len(problems)} problem(s) found: {problems[0]}")
