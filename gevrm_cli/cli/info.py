"""`gevrm info X.h5`: what a dataset holds; `--validate` checks every chunk and index."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich import box
from rich.table import Table

from gevrm_cli.cli.console import err, human_bytes, kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt
from gevrm_cli.errors import ConfigError, DatasetFormatError

STATS_MODES = ("summary", "full", "none")


def _num(x: float | None, digits: int = 3) -> str:
    if x is None:
        return ""
    if x != 0 and abs(x) < 1e-6:  # float noise in a constant column's std, not a value to read
        return "0"
    return f"{x:.{digits}g}"


def _span(v: list[float] | None) -> str:
    """One number, or the range over a key's dimensions."""
    if not v:
        return ""
    lo, hi = min(v), max(v)
    return _num(lo) if _num(lo, 2) == _num(hi, 2) else f"{_num(lo, 2)}…{_num(hi, 2)}"


def _table(title: str) -> Table:
    # no outer frame, one space between columns: 8 numeric columns still fit 80 characters
    return Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 1))


def _flat(v: Any) -> list[float]:
    return [float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)] if v is not None else []


def stats_table(stats: dict[str, Any], shapes: dict[str, Any], full: bool = False) -> Table:
    """Per-key statistics that fit 80 columns: a summary row per key (ranges over its dimensions),
    or with ``full`` one row per dimension."""
    if not full:
        t = _table("per-key statistics (ranges over dimensions; each dimension: --stats full)")
        for col in ("key", "shape", "min", "max", "mean", "std"):
            t.add_column(col, justify="left" if col in ("key", "shape") else "right", no_wrap=col != "key")
        for k, st in stats.items():
            mins, maxs = _flat(st.get("min")), _flat(st.get("max"))
            t.add_row(
                k,
                "×".join(str(d) for d in shapes.get(k, [])) or ("" if k.startswith("cameras/") else "1"),
                _num(min(mins)) if mins else "",
                _num(max(maxs)) if maxs else "",
                _span(_flat(st.get("mean"))),
                _span(_flat(st.get("std"))),
            )
        return t
    t = _table("per-dimension statistics")
    for col in ("key", "mean", "std", "min", "max", "q01", "q99"):
        t.add_column(col, justify="left" if col == "key" else "right", no_wrap=col != "key")
    for k, st in stats.items():
        cols = {c: _flat(st.get(c)) for c in ("mean", "std", "min", "max", "q01", "q99")}
        dims = max(len(v) for v in cols.values())
        for d in range(dims):
            t.add_row(
                f"{k}[{d}]" if dims > 1 else k,
                *(_num(v[d]) if d < len(v) else "" for v in cols.values()),
            )
    return t


def info(
    path: Annotated[Path, typer.Argument(help="A gevrm HDF5 dataset.")],
    validate: Annotated[
        bool, typer.Option("--validate", help="Decode every chunk and check all indices.")
    ] = False,
    stats: Annotated[
        str,
        typer.Option(
            "--stats",
            help="summary: one row per key (ranges over its dimensions); full: one row per dimension; none.",
        ),
    ] = "summary",
    no_stats: Annotated[bool, typer.Option("--no-stats", hidden=True, help="Same as --stats none.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Summarise a gevrm HDF5 dataset: episodes, frames, cameras, language windows, statistics.

    Examples:
        gevrm info calvin_d.h5
        gevrm info calvin_d.h5 --stats full
        gevrm info calvin_d.h5 --validate --json
    """
    if stats not in STATS_MODES:
        raise ConfigError("--stats", stats, f"must be one of {', '.join(STATS_MODES)}")
    if no_stats:
        stats = "none"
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
        if stats != "none" and s["stats"]:
            out.print(stats_table(s["stats"], s["keys"], full=stats == "full"))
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
