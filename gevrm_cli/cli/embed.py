"""`gevrm embed CKPT --data X.h5`: export a policy's state encodings z, ẑ for a t-SNE view.

gevrm embed runs/policy/checkpoints/last --data mini.h5 --out runs/embeddings.npz
gevrm embed runs/policy/checkpoints/last --data calvin_d.h5 --out emb.h5 --max-samples 2000 --json
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import kv_table, out, progress
from gevrm_cli.cli.options import DataOpt, DeviceOpt, JsonOpt, OutOpt, SeedOpt, SetOpt


def embed(
    checkpoint: Annotated[Path, typer.Argument(help="Policy checkpoint (from `gevrm train policy`).")],
    data: DataOpt,
    out_path: OutOpt = Path("runs/embeddings.npz"),
    stride: Annotated[int, typer.Option("--stride", min=1, help="Embed every n-th frame.")] = 1,
    max_samples: Annotated[
        int, typer.Option("--max-samples", min=1, help="At most this many frames.")
    ] = 5000,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per forward pass.")] = 64,
    perturb: Annotated[
        Optional[str],
        typer.Option("--perturb", help="Perturb frames first: shift, rotation, color, occlusion, noise."),
    ] = None,
    overrides: SetOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    as_json: JsonOpt = False,
) -> None:
    """Export z (current state) and ẑ (goal state) embeddings with episode, frame and task.

    Goals are relabelled as in the checkpoint's training recipe unless overridden with
    --set goal.mode=fixed --set goal.offset=10. Output: .npz or .h5.

    Examples:
        gevrm embed runs/policy/checkpoints/last --data mini.h5 --out runs/embeddings.npz
        gevrm embed runs/policy/checkpoints/last --data calvin_d.h5 --out emb.h5 --max-samples 2000
        gevrm embed runs/policy/checkpoints/last --data calvin_d.h5 --out emb_rot.npz --perturb rotation
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.locks import output_lock
    from gevrm_cli.train.embed import EmbedConfig, export_embeddings
    from gevrm_cli.utils import to_json_text, write_json

    cfg = load_config(
        EmbedConfig,
        None,
        overrides,
        checkpoint=str(checkpoint),
        data=str(data),
        out=str(out_path),
        stride=stride,
        max_samples=max_samples,
        batch_size=batch_size,
        perturb=perturb,
        seed=seed,
        device=device,
    )
    with output_lock(cfg.out):
        with progress("frame", enabled=not as_json) as bar:
            summary = export_embeddings(cfg, progress=bar)
        write_json(Path(cfg.out).with_suffix(".json"), summary)
    if as_json:
        out.print_json(to_json_text(summary))
    else:
        out.print(kv_table("gevrm embed", summary))
