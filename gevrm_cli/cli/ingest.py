"""`gevrm ingest FORMAT SRC --out X.h5`: one gevrm HDF5 file from CALVIN, Bridge or teleop data.

Examples:
    gevrm ingest calvin task_D_D/training --out calvin_d.h5 --resize 128x128 --workers 2
    gevrm ingest calvin calvin_debug_dataset/validation --out debug_val.h5 --codec jpeg --jpeg-quality 95
    gevrm ingest calvin task_D_D/training --out calvin_d.h5 --resume    # after an interruption
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from gevrm_cli.cli.console import err, human_bytes, kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt, OverwriteOpt, ResumeOpt, WorkersOpt
from gevrm_cli.data.schema import DEFAULT_CHUNK_FRAMES, DEFAULT_CODEC
from gevrm_cli.errors import ConfigError
from gevrm_cli.locks import output_lock

app = typer.Typer(no_args_is_help=True, help="Convert a dataset into the gevrm HDF5 format.")

SrcArg = Annotated[Path, typer.Argument(help="Source folder or file.")]
OutReq = Annotated[
    Path, typer.Option("--out", "-o", help="Output .h5 file (written as .partial, renamed at the end).")
]
CodecOpt = Annotated[
    str, typer.Option("--codec", help="Image storage: none|gzip|lzf|zstd|lz4 (lossless) or jpeg|png.")
]
QualityOpt = Annotated[
    int, typer.Option("--jpeg-quality", min=1, max=100, help="JPEG quality for --codec jpeg.")
]
ResizeOpt = Annotated[
    Optional[str],
    typer.Option("--resize", help="Resize every camera, HEIGHTxWIDTH or one number (e.g. 128)."),
]
CamerasOpt = Annotated[
    Optional[str], typer.Option("--cameras", help="Comma-separated cameras to keep (default: all).")
]
ChunkOpt = Annotated[
    int, typer.Option("--chunk-frames", min=1, help="Frames per HDF5 chunk (lossless codecs).")
]
SkipBadOpt = Annotated[
    bool, typer.Option("--skip-bad", help="Skip unreadable inputs and list them, instead of stopping.")
]


def parse_resize(value: str | None) -> tuple[int, int] | None:
    if not value:
        return None
    try:
        parts = [int(v) for v in value.lower().replace("x", ",").split(",")]
    except ValueError:
        raise ConfigError("--resize", value, "expected HEIGHTxWIDTH (e.g. 128x128) or one number") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise ConfigError("--resize", value, "expected HEIGHTxWIDTH")
    return parts[0], parts[1]


def parse_list(value: str | None) -> tuple[str, ...] | None:
    return tuple(v.strip() for v in value.split(",") if v.strip()) if value else None


def common_kwargs(
    out_path: Path,
    cameras: str | None,
    resize: str | None,
    codec: str,
    jpeg_quality: int,
    chunk_frames: int,
    workers: int,
    skip_bad: bool,
    resume: bool,
    overwrite: bool,
) -> dict[str, Any]:
    return {
        "out": out_path,
        "cameras": parse_list(cameras),
        "resize": parse_resize(resize),
        "codec": codec,
        "jpeg_quality": jpeg_quality,
        "chunk_frames": chunk_frames,
        "workers": workers,
        "skip_bad": skip_bad,
        "resume": resume,
        "overwrite": overwrite,
        "created_by": "gevrm " + " ".join(sys.argv[1:]),
    }


def render_summary(summary: Any, as_json: bool) -> None:
    """Terminal table (or JSON on stdout), and the same numbers in ``<out>.ingest.json``."""
    from gevrm_cli.utils import to_json_text, write_json

    d = summary.as_dict()
    write_json(Path(summary.out).with_suffix(".ingest.json"), d)
    if as_json:
        print(to_json_text(d))
        return
    rows = {
        "output": summary.out,
        "episodes": summary.episodes,
        "frames": summary.frames,
        "language windows": summary.windows,
        "cameras": ", ".join(f"{k} ({v})" for k, v in summary.cameras.items()) or "none",
        "size": f"{human_bytes(summary.bytes)} (raw {human_bytes(summary.raw_bytes)}, {summary.compression_ratio:.1f}x)",
        "time": f"{summary.seconds:.1f} s ({summary.frames_per_s:,.0f} frames/s)",
    }
    if summary.resumed_from_item:
        rows["resumed"] = f"from work item {summary.resumed_from_item}"
    for k, v in summary.extra.items():
        rows[k.replace("_", " ")] = v
    out.print(kv_table(f"ingest {summary.source_format}", rows))
    for note in summary.notes:
        err.print(f"[yellow]note:[/yellow] {note}", highlight=False)
    if summary.skipped:
        err.print(f"[yellow]skipped {len(summary.skipped)} bad input(s):[/yellow]")
        for p, why in summary.skipped[:20]:
            err.print(f"  {p}: {why}", highlight=False)
        if len(summary.skipped) > 20:
            err.print(
                f"  … and {len(summary.skipped) - 20} more (see {Path(summary.out).with_suffix('.ingest.json')})"
            )


@app.command("calvin")
def calvin(
    src: SrcArg,
    out_path: OutReq,
    cameras: CamerasOpt = None,
    resize: ResizeOpt = None,
    codec: CodecOpt = DEFAULT_CODEC,
    jpeg_quality: QualityOpt = 95,
    chunk_frames: ChunkOpt = DEFAULT_CHUNK_FRAMES,
    depth: Annotated[bool, typer.Option("--depth", help="Also keep depth_static / depth_gripper.")] = False,
    frames: Annotated[
        Optional[str], typer.Option("--frames", help="Frame-id range FIRST:LAST (inclusive).")
    ] = None,
    lang_folder: Annotated[
        str, typer.Option("--lang-folder", help="Language annotation folder.")
    ] = "lang_annotations",
    no_lang: Annotated[
        bool, typer.Option("--no-lang", help="Ingest without language annotations if they are missing.")
    ] = False,
    workers: WorkersOpt = 0,
    skip_bad: SkipBadOpt = False,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Ingest a CALVIN split folder (training/ or validation/).

    Examples:
        gevrm ingest calvin task_D_D/training --out calvin_d.h5 --resize 128 --workers 2
    """
    from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin

    rng = None
    if frames:
        try:
            a, b = (int(v) for v in frames.split(":"))
        except ValueError:
            raise ConfigError("--frames", frames, "expected FIRST:LAST frame ids") from None
        rng = (a, b)
    opts = CalvinOptions(
        **common_kwargs(
            out_path, cameras, resize, codec, jpeg_quality, chunk_frames, workers, skip_bad, resume, overwrite
        ),
        depth=depth,
        frame_range=rng,
        lang_folder=lang_folder,
        require_lang=not no_lang,
    )
    with output_lock(out_path):  # before --overwrite or --resume touch anything
        with progress("frames", enabled=not as_json) as p:
            summary = ingest_calvin(src, opts, progress=p)
        render_summary(summary, as_json)


InstrFromPathOpt = Annotated[
    bool,
    typer.Option(
        "--instruction-from-path",
        help="Give a trajectory without an instruction one made from its task folder name.",
    ),
]


@app.command("bridge")
def bridge(
    src: SrcArg,
    out_path: OutReq,
    fmt: Annotated[
        Optional[str], typer.Option("--format", help="raw|numpy|rlds (default: detected from SRC).")
    ] = None,
    cameras: CamerasOpt = None,
    resize: ResizeOpt = None,
    codec: CodecOpt = DEFAULT_CODEC,
    jpeg_quality: QualityOpt = 95,
    chunk_frames: ChunkOpt = DEFAULT_CHUNK_FRAMES,
    instruction_from_path: InstrFromPathOpt = False,
    all_paraphrases: Annotated[
        bool,
        typer.Option(
            "--all-paraphrases", help="One language window per lang.txt line (default: the first only)."
        ),
    ] = False,
    split: Annotated[
        Optional[str],
        typer.Option("--split", help="RLDS/numpy: only this split (train, val; default: all)."),
    ] = None,
    workers: WorkersOpt = 0,
    skip_bad: SkipBadOpt = False,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Ingest BridgeData V2: raw trajectories, numpy out.npy files or RLDS bridge_dataset shards.

    Actions are relabelled like bridge_data_v2 (reached-state deltas, binarised gripper) and
    stored as `actions`; the commanded ones are kept as `raw_actions`, full_state as `state`.

    Examples:
        gevrm ingest bridge bridgedata_raw/bridge_data_v2 --out bridge.h5 --resize 128 --workers 2
        gevrm ingest bridge bridge_dataset/1.0.0 --out bridge_train.h5 --split train --cameras images0
        gevrm ingest bridge bridgedata_numpy_256 --out bridge.h5 --format numpy --resume
    """
    from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge

    opts = BridgeOptions(
        **common_kwargs(
            out_path, cameras, resize, codec, jpeg_quality, chunk_frames, workers, skip_bad, resume, overwrite
        ),
        format=fmt,
        instruction_from_path=instruction_from_path,
        all_paraphrases=all_paraphrases,
        split=split,
    )
    with output_lock(out_path):  # before --overwrite or --resume touch anything
        with progress("frames", enabled=not as_json) as p:
            summary = ingest_bridge(src, opts, progress=p)
        render_summary(summary, as_json)


@app.command("teleop")
def teleop(
    src: SrcArg,
    out_path: OutReq,
    cameras: CamerasOpt = None,
    resize: ResizeOpt = None,
    codec: CodecOpt = DEFAULT_CODEC,
    jpeg_quality: QualityOpt = 95,
    chunk_frames: ChunkOpt = DEFAULT_CHUNK_FRAMES,
    require_instruction: Annotated[
        bool, typer.Option("--require-instruction", help="Stop on a trajectory without instruction.txt.")
    ] = False,
    workers: WorkersOpt = 0,
    skip_bad: SkipBadOpt = False,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Ingest teleop demonstrations in the generic folder format of datasets/teleop.md.

    One folder per trajectory: <camera>.mp4 or <camera>/ images, actions.npy|csv, optional
    state.npy|csv, instruction.txt, and meta.json (fps, cameras, action description).

    Examples:
        gevrm ingest teleop ur5_demos --out ur5.h5 --resize 128 --workers 2
        gevrm ingest teleop ur5_demos --out ur5.h5 --cameras front --codec jpeg --skip-bad
    """
    from gevrm_cli.data.ingest.teleop import TeleopOptions, ingest_teleop

    opts = TeleopOptions(
        **common_kwargs(
            out_path, cameras, resize, codec, jpeg_quality, chunk_frames, workers, skip_bad, resume, overwrite
        ),
        require_instruction=require_instruction,
    )
    with output_lock(out_path):  # before --overwrite or --resume touch anything
        with progress("frames", enabled=not as_json) as p:
            summary = ingest_teleop(src, opts, progress=p)
        render_summary(summary, as_json)


@app.command("lerobot")
def lerobot(
    src: SrcArg,
    out_path: OutReq,
    cameras: CamerasOpt = None,
    resize: ResizeOpt = None,
    codec: CodecOpt = DEFAULT_CODEC,
    jpeg_quality: QualityOpt = 95,
    chunk_frames: ChunkOpt = DEFAULT_CHUNK_FRAMES,
    workers: WorkersOpt = 0,
    skip_bad: SkipBadOpt = False,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Ingest a local LeRobotDataset folder (codebase v2.0, v2.1 or v3.0; parquet + mp4).

    Cameras are the video/image features with the `observation.images.` prefix dropped.

    Examples:
        gevrm ingest lerobot ~/.cache/huggingface/lerobot/lerobot/pusht --out pusht.h5
        gevrm ingest lerobot my_so100_set --out so100.h5 --cameras top --resize 128 --workers 2
    """
    from gevrm_cli.data.ingest.lerobot import LeRobotOptions, ingest_lerobot

    opts = LeRobotOptions(
        **common_kwargs(
            out_path, cameras, resize, codec, jpeg_quality, chunk_frames, workers, skip_bad, resume, overwrite
        )
    )
    with output_lock(out_path):  # before --overwrite or --resume touch anything
        with progress("frames", enabled=not as_json) as p:
            summary = ingest_lerobot(src, opts, progress=p)
        render_summary(summary, as_json)
