"""`gevrm export lerobot X.h5 --out DIR`: a gevrm dataset as a LeRobotDataset v3.0 folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import kv_table, out, progress
from gevrm_cli.cli.options import DataArg, JsonOpt, OverwriteOpt

app = typer.Typer(no_args_is_help=True, help="Write a gevrm dataset in another ecosystem's format.")


@app.command("lerobot")
def lerobot(
    src: DataArg,
    out_dir: Annotated[
        Path,
        typer.Option("--out", "-o", help="Output dataset folder (written as .partial, renamed at the end)."),
    ],
    action_key: Annotated[
        str, typer.Option("--action-key", help="Per-frame key exported as LeRobot's `action`.")
    ] = "actions",
    state_key: Annotated[
        Optional[str],
        typer.Option(
            "--state-key", help="Key exported as `observation.state` (default: state, else robot_obs)."
        ),
    ] = None,
    cameras: Annotated[
        Optional[str], typer.Option("--cameras", help="Comma-separated cameras to export (default: all).")
    ] = None,
    video_codec: Annotated[
        str, typer.Option("--video-codec", help="mp4v (MPEG-4, fast) or vp09 (VP9, smaller, slow to encode).")
    ] = "mp4v",
    robot_type: Annotated[
        Optional[str], typer.Option("--robot-type", help="info.json robot_type (default: from the dataset).")
    ] = None,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Export a gevrm HDF5 dataset as a LeRobotDataset v3.0 folder (parquet + mp4 + meta/).

    `actions` becomes `action`, `state` (or `robot_obs`) `observation.state`, other per-frame keys
    keep their names, each camera becomes the video feature `observation.images.<camera>`, and
    each frame's task is the instruction of the language window covering it.

    Examples:
        gevrm export lerobot calvin_d.h5 --out calvin_d_lerobot
        gevrm export lerobot calvin_d.h5 --out calvin_rel --action-key rel_actions --cameras rgb_static
        gevrm export lerobot bridge.h5 --out bridge_lerobot --robot-type widowx --overwrite
    """
    from gevrm_cli.data.export_lerobot import LeRobotExportOptions, export_lerobot
    from gevrm_cli.utils import to_json_text

    opts = LeRobotExportOptions(
        out=out_dir,
        action_key=action_key,
        state_key=state_key,
        cameras=tuple(c.strip() for c in cameras.split(",") if c.strip()) if cameras else None,
        video_codec=video_codec,
        robot_type=robot_type,
        overwrite=overwrite,
    )
    with progress("frames", enabled=not as_json) as p:
        s = export_lerobot(src, opts, progress=p)
    if as_json:
        print(to_json_text(s))
        return
    rows = {
        "output": s["out"],
        "episodes": s["episodes"],
        "frames": s["frames"],
        "tasks": s["tasks"],
        "features": ", ".join(f"{k} ← {v}" for k, v in s["features"].items()),
        "videos": ", ".join(s["cameras"].values()) or "none",
        "video codec": s["video_codec"],
        "time": f"{s['seconds']:.1f} s",
    }
    out.print(kv_table("export lerobot (v3.0)", rows))
