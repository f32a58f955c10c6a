"""`gevrm generate`: sample goal videos with a trained planner into a generated-goals HDF5.

    gevrm generate runs/planner --data mini.h5 --out gen.h5
    gevrm generate runs/planner --data calvin_d.h5 --condition-frames 5 --frames 51 \\
        --steps 50 --cfg 7 --episodes 0,1,2 --out gen.h5
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt, OverwriteOpt, SeedOpt, positional, required_input
from gevrm_cli.locks import output_lock
from gevrm_cli.utils import to_json_text, write_json


def _episodes(text: str | None) -> list[int] | None:
    from gevrm_cli.errors import ConfigError

    if not text:
        return None
    eps: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                eps.extend(range(int(a), int(b) + 1))
            elif part:
                eps.append(int(part))
        except ValueError:
            raise ConfigError("--episodes", text, "expected a list like 0,3,5-9") from None
    return eps


def generate(
    # Required, so listed before the defaulted PLANNER argument (Python's order; the CLI takes any order).
    data: Annotated[Path, typer.Option("--data", help="Source gevrm HDF5 dataset with language windows.")],
    planner: Annotated[
        Optional[Path],
        typer.Argument(help="Planner checkpoint or run folder (`gevrm train planner`).", show_default=False),
    ] = None,
    # --planner was the only spelling before PLANNER became positional; kept hidden so scripts keep working.
    planner_opt: Annotated[
        Optional[Path], typer.Option("--planner", hidden=True, help="Same as PLANNER.")
    ] = None,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Generated-goals HDF5 to write.")] = Path(
        "gen.h5"
    ),
    condition_frames: Annotated[
        int, typer.Option("--condition-frames", help="Given context frames (GEVRM: 5).")
    ] = 5,
    frames: Annotated[
        Optional[int],
        typer.Option("--frames", help="Frames per clip incl. context (default: training length)."),
    ] = None,
    steps: Annotated[
        Optional[int], typer.Option("--steps", help="Euler sampling steps (default: the planner's).")
    ] = None,
    cfg_scale: Annotated[
        Optional[float], typer.Option("--cfg", help="Text guidance scale (default: the planner's).")
    ] = None,
    episodes: Annotated[
        Optional[str], typer.Option("--episodes", help="Episodes to use, e.g. 0,3,5-9 (default: all).")
    ] = None,
    max_samples: Annotated[
        Optional[int], typer.Option("--max-samples", min=1, help="At most this many clips.")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Clips sampled at once.")] = 4,
    seed: SeedOpt = 0,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:1, auto.")] = "auto",
    precision: Annotated[
        str, typer.Option("--precision", help="auto (bf16 autocast on CUDA, fp32 on CPU), fp32 or bf16.")
    ] = "auto",
    no_ema: Annotated[bool, typer.Option("--no-ema", help="Use the raw weights instead of the EMA.")] = False,
    reconstruct: Annotated[
        bool,
        typer.Option(
            "--reconstruct",
            help="Write the planner VAE's reconstruction of each reference clip instead of a plan "
            "(the ceiling of the plans' metrics: what the VAE alone loses).",
        ),
    ] = False,
    copy_last: Annotated[
        bool,
        typer.Option(
            "--copy-last",
            help="Write the last condition frame repeated, a no-motion plan: the bar a planner's "
            "per-frame SSIM/PSNR must clear.",
        ),
    ] = False,
    training_clips: Annotated[
        bool,
        typer.Option(
            "--training-clips",
            help="Sample the planner's own training clips (its recorded stride, max_clips and held ends; "
            "--data must be the file they came from) instead of one clip per language window: an "
            "overfit check.",
        ),
    ] = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Sample goal videos for the dataset's language windows and write a generated-goals HDF5.

    Each clip starts with --condition-frames real frames and the window's instruction; the
    ground truth of the same rows is stored beside it (`reference`) for `gevrm metrics`.
    A JSON summary is written next to the output (gen.h5 -> gen.json).

    Examples:
        gevrm generate runs/planner --data mini.h5 --out gen.h5
        gevrm generate runs/planner --data calvin_d.h5 --frames 51 --steps 50 --cfg 7 --out gen.h5
        gevrm generate runs/planner --data mini.h5 --reconstruct --out recon.h5   # VAE ceiling
        gevrm generate runs/overfit --data mini.h5 --training-clips --out of.h5   # what it trained on
    """
    from gevrm_cli.train.generate import GenerateConfig, generate_goals

    planner = positional(planner, planner_opt, "PLANNER", "--planner")
    planner = required_input(planner, "PLANNER", "gevrm generate PLANNER --data DATA")
    cfg = GenerateConfig(
        planner=str(planner),
        data=str(data),
        out=str(out_path),
        condition_frames=condition_frames,
        frames=frames,
        steps=steps,
        cfg_scale=cfg_scale,
        episodes=_episodes(episodes),
        max_samples=max_samples,
        batch_size=batch_size,
        seed=seed,
        device=device,
        precision=precision,
        ema=not no_ema,
        overwrite=overwrite,
        reconstruct=reconstruct,
        copy_last=copy_last,
        training_clips=training_clips,
    )
    with output_lock(out_path):  # before --overwrite replaces anything
        with progress("clip", enabled=not as_json) as bar:
            result = generate_goals(cfg, progress=bar)
        summary = result.summary()
        write_json(out_path.with_suffix(".json"), summary)
    if as_json:
        out.print_json(to_json_text(summary))
    else:
        out.print(kv_table("gevrm generate", summary))
