"""`gevrm encode`: VAE-encode the training clips once, for fast planner training.

gevrm encode runs/vae --data mini.h5 --out mini_latents.h5 --set clips.frames=17 --set clips.size=64
gevrm train planner mini_latents.h5 --recipe recipes/minicalvin/planner.yaml --vae runs/vae
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import kv_table, out, progress
from gevrm_cli.cli.options import (
    JsonOpt,
    OverwriteOpt,
    RecipeOpt,
    SeedOpt,
    SetOpt,
    positional,
    required_input,
)
from gevrm_cli.locks import output_lock
from gevrm_cli.utils import to_json_text, write_json


def encode(
    # Required, so listed before the defaulted VAE argument (Python's order; the CLI takes any order).
    data: Annotated[Path, typer.Option("--data", help="Source gevrm HDF5 dataset.")],
    vae: Annotated[
        Optional[Path],
        typer.Argument(
            help="VAE checkpoint or run folder (`gevrm train vae`), or the released OpenSora-VAE-v1.2 folder.",
            show_default=False,
        ),
    ] = None,
    # --vae was the only spelling before VAE became positional; kept hidden so scripts keep working.
    vae_opt: Annotated[Optional[Path], typer.Option("--vae", hidden=True, help="Same as VAE.")] = None,
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Latents HDF5 to write.")] = Path(
        "latents.h5"
    ),
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    seed: SeedOpt = 0,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:1, auto.")] = "auto",
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Encode every training clip with the VAE once; `gevrm train planner LATENTS` then skips the VAE.

    Clip settings come from --set clips.* (or a recipe with a `clips:` section); use the planner
    recipe's values. A JSON summary is written next to the output. VAE may be the released
    hpcai-tech/OpenSora-VAE-v1.2 folder (architecture: --set vae_model.*, default OpenSoraVAE_V1_2).
    Under `torchrun --nproc-per-node N` each rank encodes its slice and rank 0 merges one output.

    Examples:
        gevrm encode runs/vae --data mini.h5 --out mini_latents.h5 --set clips.frames=17 --set clips.size=64
        gevrm encode runs/calvin/vae --data calvin_abc.h5 --set clips.frames=51 --set clips.size=256 --device cuda
        torchrun --nproc-per-node 8 --no-python gevrm encode weights/OpenSora-VAE-v1.2 --data calvin_abc.h5 --device cuda
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.train.distributed import is_main_process
    from gevrm_cli.train.encode import EncodeConfig, encode_latents

    vae = required_input(positional(vae, vae_opt, "VAE", "--vae"), "VAE", "gevrm encode VAE --data DATA")
    cfg = load_config(
        EncodeConfig,
        recipe,
        overrides,
        vae=str(vae),
        data=str(data),
        out=str(out_path),
        seed=seed,
        device=device,
        overwrite=overwrite,
    )
    with output_lock(out_path):  # before --overwrite replaces anything
        with progress("clip", enabled=not as_json and is_main_process()) as bar:
            summary = encode_latents(cfg, progress=bar)
        if not is_main_process():
            return  # rank 0 merged the output and reports
        write_json(out_path.with_suffix(".json"), summary)
    if as_json:
        out.print_json(to_json_text(summary))
    else:
        out.print(kv_table("gevrm encode", summary))
