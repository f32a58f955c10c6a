"""`gevrm metrics`: FID, FVD, LPIPS, SSIM and PSNR of generated goals (GEVRM paper, Table 1).

gevrm metrics runs/generate/goals.h5 --metrics ssim,psnr
gevrm metrics runs/generate/goals.h5 --metrics fid,fvd,lpips,ssim,psnr --weights-dir ~/weights --splits 10
gevrm metrics gen_videos/ --reference gt_videos/ --metrics lpips,ssim,psnr --per-timestep --json

Without --out the result goes to GENERATED_metrics.json beside the input and is merged, metric by
metric, into what an earlier run on the same frames left there (so `-m fid` then `-m ssim` keeps
both); --out writes exactly this run.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.table import Table

from gevrm_cli.cli.console import err, out, progress
from gevrm_cli.cli.options import DeviceOpt, JsonOpt, SeedOpt
from gevrm_cli.errors import ConfigError
from gevrm_cli.locks import output_lock

if TYPE_CHECKING:
    from gevrm_cli.metrics.run import MetricsResult


def _note(message: str) -> None:
    # soft_wrap: one message = one stderr line, whatever the terminal width (logs are grepped).
    err.print(message, soft_wrap=True, highlight=False)


# size: a Typer command: most of its lines declare its options and their help; metrics.run does the work
def metrics(
    generated: Annotated[
        Path,
        typer.Argument(help="Generated-goals HDF5 (from `gevrm generate`) or a folder of videos/images."),
    ],
    reference: Annotated[
        Optional[Path],
        typer.Option(
            "--reference", help="Ground truth, when not inside GENERATED: folder or generated-goals HDF5."
        ),
    ] = None,
    metric_list: Annotated[
        str, typer.Option("--metrics", "-m", help="Comma-separated: fid, fvd, fvd_pair, lpips, ssim, psnr.")
    ] = "fid,fvd,lpips,ssim,psnr",
    weights_dir: Annotated[
        Optional[Path],
        typer.Option(
            "--weights-dir",
            help="Folder with the pretrained metric weights (searched before the torch hub cache).",
        ),
    ] = None,
    download: Annotated[
        bool, typer.Option("--download", help="Download missing weights (sha256-checked).")
    ] = False,
    per_timestep: Annotated[
        bool, typer.Option("--per-timestep", help="Also report each metric's curve over the horizon.")
    ] = False,
    exclude_cond: Annotated[
        bool,
        typer.Option(
            "--exclude-cond-frames/--include-cond-frames",
            help="Leave the given condition frames out of every metric.",
        ),
    ] = True,
    condition_frames: Annotated[
        Optional[int],
        typer.Option("--condition-frames", min=0, help="Override the file's condition_frames (folders: 0)."),
    ] = None,
    short_clips: Annotated[
        str,
        typer.Option(
            "--short-clips", help="FVD clips under 16 frames: error, or pad (repeat the last frame)."
        ),
    ] = "error",
    fvd_protocol: Annotated[
        Optional[str],
        typer.Option(
            "--fvd-protocol",
            help="FVD as its publishers compute it: stylegan-v (squash to 224², biased covariance) or "
            "videogpt (I3D BatchNorm eps 1e-5, centre crop, unbiased covariance). Default: the protocol "
            "of the detector file found (i3d_torchscript.pt → stylegan-v, i3d_pretrained_400.pt → videogpt).",
        ),
    ] = None,
    splits: Annotated[
        int, typer.Option("--splits", min=1, help="FID/FVD ± std over this many disjoint random subsets.")
    ] = 1,
    fid_dims: Annotated[
        int, typer.Option("--fid-dims", help="Inception feature size: 2048 (standard), 768, 192, 64.")
    ] = 2048,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per network forward.")] = 32,
    out_path: Annotated[
        Optional[Path],
        typer.Option(
            "--out",
            "-o",
            help="JSON result of this run (default: merged into GENERATED_metrics.json beside the input).",
        ),
    ] = None,
    as_json: JsonOpt = False,
    force: Annotated[
        bool, typer.Option("--force", help="Compute FID/FVD even below the sample floors.")
    ] = False,
    device: DeviceOpt = "cpu",
    seed: SeedOpt = 0,
    skip_hashes: Annotated[
        Optional[str],
        typer.Option(
            "--unsafe-skip-weight-hashes",
            hidden=True,
            metavar="FILE,...",
            help="Tests only: accept these weight files (by name) whatever their hash; all others are checked.",
        ),
    ] = None,
) -> None:
    """Score generated goal images/videos against the ground truth: FID, FVD, LPIPS, SSIM, PSNR.

    Prints mean ± std in the layout of the paper's Table 1 and writes the same numbers, per-video
    and per-frame values, N, resolution, implementation and weight hashes as JSON.

    Examples:
        gevrm metrics runs/generate/goals.h5 --metrics ssim,psnr
        gevrm metrics goals.h5 --weights-dir ~/weights --splits 10 --out runs/metrics.json
        gevrm metrics gen/ --reference gt/ --metrics lpips,ssim,psnr --per-timestep --json
    """
    from gevrm_cli.metrics.report import merge_results
    from gevrm_cli.metrics.run import MetricsConfig, compute_metrics
    from gevrm_cli.utils import run_metadata, to_json_text, write_json

    names = tuple(m.strip().lower() for m in metric_list.split(",") if m.strip())
    if not names:
        raise ConfigError("--metrics", metric_list, "choose at least one metric")
    cfg = MetricsConfig(
        generated=generated,
        reference=reference,
        metrics=names,
        weights_dir=weights_dir,
        download=download,
        skip_hash_files=tuple(f.strip() for f in (skip_hashes or "").split(",") if f.strip()),
        fvd_protocol=fvd_protocol,
        per_timestep=per_timestep,
        exclude_cond_frames=exclude_cond,
        condition_frames=condition_frames,
        short_clips=short_clips,
        fid_dims=fid_dims,
        splits=splits,
        force=force,
        batch_frames=batch_size,
        device=device,
        seed=seed,
    )
    if cfg.skip_hash_files:
        _note(
            f"[yellow]warning:[/yellow] hash checks skipped for {', '.join(cfg.skip_hash_files)} "
            "(--unsafe-skip-weight-hashes); results using them are marked unverified"
        )
    dest = out_path or generated.with_name(generated.stem + "_metrics.json")
    with output_lock(dest):
        with progress("videos", enabled=not as_json) as bar:
            result = compute_metrics(cfg, progress=bar)
        data = result.to_dict()
        data["meta"] = run_metadata()
        if out_path is not None:
            written, wrote = data, f"wrote {out_path}"
        else:
            written, kept, dropped = merge_results(dest, data)
            wrote = f"wrote {dest}"
            if kept:
                wrote += f" (kept {', '.join(kept)} from the earlier run on the same frames)"
            if dropped:
                wrote += f" (replaced {', '.join(dropped)} of an earlier run on other inputs/frames)"
        write_json(dest, written)
    if as_json:
        out.print_json(to_json_text(data))
        _note(wrote)
        return

    _print_tables(result, generated.name, cfg.exclude_cond_frames, per_timestep)
    for msg in result.lossy:
        _note(f"[yellow]note:[/yellow] lossy input — {msg}; pixel metrics include compression error")
    for msg in result.warnings:
        _note(f"[yellow]warning:[/yellow] {msg}")
    unverified = [w["file"] for ws in result.weights.values() for w in ws if w["file"] in cfg.skip_hash_files]
    if unverified:
        _note(
            f"[yellow]warning:[/yellow] unverified weights ({', '.join(unverified)}): these numbers are not "
            "comparable with published ones"
        )
    _note(wrote)


def _print_tables(result: MetricsResult, name: str, exclude_cond: bool, per_timestep: bool) -> None:
    """The summary table (mean ± std per metric) and, when asked, the per-timestep one."""
    from gevrm_cli.metrics.report import LABELS, table_row

    header, row = table_row(result.summaries)
    table = Table(title="Goal generation quality (mean ± std)", title_justify="left")
    table.add_column("Input", style="bold")
    for h in header:
        table.add_column(h, justify="right")
    table.add_row(name, *row)
    c = result.counts
    table.caption = (
        f"N = {c['n_videos']} videos × {c['evaluated_frames']} frames scored "
        f"({c['frames_per_video']} per video, {c['condition_frames']} condition "
        f"frame{'' if c['condition_frames'] == 1 else 's'} "
        f"{'excluded' if exclude_cond else 'included'}), {c['resolution'][0]}×{c['resolution'][1]}"
    )
    table.caption_justify = "left"
    out.print(table)
    if per_timestep:
        pt = Table(title="Per timestep (mean over videos)", title_justify="left")
        pt.add_column("t", justify="right")
        cols = [m for m in result.summaries if result.summaries[m].per_timestep]
        for m in cols:
            pt.add_column(LABELS[m], justify="right")
        for t in range(c["evaluated_frames"]):
            vals = []
            for m in cols:
                curve = result.summaries[m].per_timestep
                v = (curve.get("mean") or curve.get("value"))[t]
                vals.append("—" if v is None else f"{v:.4f}" if abs(v) < 1 else f"{v:.2f}")
            pt.add_row(str(t + result.settings["first_scored_frame"]), *vals)
        out.print(pt)
