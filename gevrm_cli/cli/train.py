"""`gevrm train`: train the planner's VAE, the planner's DiT, and the goal-guided policy.

gevrm train vae --recipe recipes/minicalvin/vae.yaml --data mini.h5 --out runs/vae
gevrm train planner --recipe recipes/minicalvin/planner.yaml --data mini.h5 --vae runs/vae --out runs/planner
torchrun --nproc_per_node 2 -m gevrm_cli train planner --recipe ... --data ... --vae ...
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from gevrm_cli.cli.console import err, kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt, OutOpt, RecipeOpt, ResumeOpt, SetOpt
from gevrm_cli.locks import output_lock
from gevrm_cli.utils import to_json_text

app = typer.Typer(no_args_is_help=True, help="Train the planner VAE, the planner DiT or the policy.")

TrainDataOpt = Annotated[Path, typer.Option("--data", help="A gevrm HDF5 dataset.")]
TrainSeedOpt = Annotated[Optional[int], typer.Option("--seed", help="Random seed (overrides train.seed).")]
TrainDeviceOpt = Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:1, auto.")]
StepsOpt = Annotated[Optional[int], typer.Option("--steps", help="Training steps (overrides train.steps).")]
OverwriteTrainOpt = Annotated[
    bool, typer.Option("--overwrite", help="Delete existing checkpoints in --out first.")
]
InitOpt = Annotated[
    Optional[Path],
    typer.Option("--init", help="Start from these weights (a checkpoint folder or run folder)."),
]
DryRunOpt = Annotated[
    bool,
    typer.Option(
        "--dry-run",
        help="Read no data and train nothing: print parameters, optimizer/EMA/checkpoint bytes, activation "
        "memory with and without checkpointing and per-GPU memory under DDP and FSDP (train/dry_run.py).",
    ),
]
GpusOpt = Annotated[int, typer.Option("--gpus", help="GPUs (processes) the --dry-run estimate assumes.")]


def _main() -> bool:
    from gevrm_cli.train.distributed import is_main_process

    return is_main_process()


def _dry_run(stage: str, cfg: object, gpus: int, as_json: bool) -> None:
    """Print the --dry-run report of a loaded recipe (no data read, nothing trained)."""
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.train import dry_run

    if gpus < 1:
        raise ConfigError("--gpus", gpus, "must be >= 1")
    report = (dry_run.planner_dry_run if stage == "planner" else dry_run.policy_dry_run)(cfg, gpus)
    if as_json:
        out.print_json(to_json_text(report))
        return
    from rich.table import Table

    table = Table(title=f"gevrm train {stage} --dry-run", show_header=False, title_justify="left")
    table.add_column("key", style="bold")
    table.add_column("value")
    for title, rows in dry_run.text_sections(report):
        table.add_row(f"[cyan]{title}[/cyan]", "")
        for k, v in rows.items():
            table.add_row(f"  {k}", v)
        table.add_section()
    out.print(table)


def _check_mode(dry_run: bool, gpus: int, data: Optional[Path], **run_only: object) -> None:
    """A training run needs --data; a dry run reads only the recipe, so options it would ignore are refused."""
    from gevrm_cli.errors import ConfigError

    if not dry_run:
        if gpus != 1:
            raise ConfigError("--gpus", gpus, "only sizes a --dry-run estimate (torchrun sets the processes)")
        if data is None:
            raise ConfigError("--data", None, "a dataset is required (or pass --dry-run to estimate memory)")
        return
    for name, value in {"data": data, **run_only}.items():
        if value not in (None, False):
            flag = "--" + {"vae_ckpt": "vae"}.get(name, name).replace("_", "-")
            raise ConfigError(flag, value, "a --dry-run reads only the recipe (and --set): drop it")


def _render(title: str, summary: dict, as_json: bool) -> None:
    from gevrm_cli.train.distributed import is_main_process

    if not is_main_process():  # under torchrun only rank 0 reports
        return
    if as_json:
        out.print_json(to_json_text(summary))
    else:
        out.print(kv_table(title, summary))


@app.command("vae")
def vae(
    data: TrainDataOpt,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: OutOpt = Path("runs/vae"),
    init: InitOpt = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteTrainOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Train (or fine-tune with --init) the planner's VAE pair: reconstruction + KL.

    Examples:
        gevrm train vae --recipe recipes/minicalvin/vae.yaml --data mini.h5 --out runs/vae
        gevrm train vae --recipe recipes/calvin_abc_d/vae.yaml --data calvin_abc.h5 --set train.steps=30000
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.train.vae import VAETrainConfig, train_vae

    fixed_train = {k: v for k, v in {"steps": steps, "seed": seed, "device": device}.items() if v is not None}
    cfg = load_config(VAETrainConfig, recipe, overrides, data=str(data), init=str(init) if init else None)
    cfg = _apply_train(cfg, fixed_train, out_dir, resume, overwrite)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_vae(cfg, progress=bar)
    _render("gevrm train vae", result.summary(), as_json)


@app.command("planner")
def planner(
    data: Annotated[
        Optional[Path], typer.Option("--data", help="A gevrm HDF5 dataset (or `gevrm encode` latents).")
    ] = None,
    vae_ckpt: Annotated[
        Optional[Path],
        typer.Option("--vae", help="VAE checkpoint from `gevrm train vae` (not needed with latents)."),
    ] = None,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: OutOpt = Path("runs/planner"),
    init: InitOpt = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteTrainOpt = False,
    dry_run: DryRunOpt = False,
    gpus: GpusOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Train the behavior planner (text- and frame-conditioned video DiT) with the rectified-flow loss.

    Examples:
        gevrm train planner --recipe recipes/minicalvin/planner.yaml --data mini.h5 --vae runs/vae --out runs/planner
        gevrm train planner --recipe recipes/calvin_abc_d/planner.yaml --data calvin_abc.h5 --vae runs/vae \\
            --set train.sharding=fsdp
        gevrm train planner --recipe recipes/calvin_abc_d/planner.yaml --dry-run --gpus 8
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.train.planner import PlannerTrainConfig, train_planner

    _check_mode(
        dry_run, gpus, data, vae_ckpt=vae_ckpt, init=init, steps=steps, seed=seed, device=device,
        resume=resume, overwrite=overwrite,
    )  # fmt: skip
    fixed_train = {k: v for k, v in {"steps": steps, "seed": seed, "device": device}.items() if v is not None}
    cfg = load_config(
        PlannerTrainConfig,
        recipe,
        overrides,
        data=str(data) if data else None,
        vae=str(vae_ckpt) if vae_ckpt else None,
        init=str(init) if init else None,
    )
    if dry_run:  # the recipe's architecture and shapes (_check_mode refused --vae/--init)
        return _dry_run("planner", cfg, gpus, as_json)
    cfg = _apply_train(cfg, fixed_train, out_dir, resume, overwrite)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_planner(cfg, progress=bar)
    _render("gevrm train planner", result.summary(), as_json)


def _apply_train(cfg, fixed: dict, out_dir: Path, resume: bool, overwrite: bool):
    """Command-line options win over the recipe's `train:` section."""
    import dataclasses

    from gevrm_cli.errors import ConfigError

    if resume and overwrite:
        raise ConfigError("--resume", True, "cannot be combined with --overwrite")
    train = dataclasses.replace(cfg.train, out=str(out_dir), resume=resume, overwrite=overwrite, **fixed)
    train.batch_line(int(os.environ.get("WORLD_SIZE", "1")))  # refuses a global_batch_size that cannot split
    return dataclasses.replace(cfg, train=train)


def _say_batch(train) -> None:
    """train.batch_size is per process: say what one optimizer step sees (once the output is ours)."""
    if _main():
        err.print(train.batch_line(int(os.environ.get("WORLD_SIZE", "1"))), soft_wrap=True)


# --- policy ----------------------------------------------------------------------------------


@app.command("policy")
def policy(
    data: Annotated[Optional[Path], typer.Option("--data", help="A gevrm HDF5 dataset.")] = None,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: OutOpt = Path("runs/policy"),
    init: InitOpt = None,
    val_data: Annotated[
        Optional[Path],
        typer.Option(
            "--val-data",
            help="Held-out gevrm HDF5: log its first-action error at every checkpoint (val_* rows of "
            "metrics.jsonl, beside the error of predicting the mean action).",
        ),
    ] = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeOpt = False,
    overwrite: OverwriteTrainOpt = False,
    dry_run: DryRunOpt = False,
    gpus: GpusOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Train the goal-guided policy: state alignment (J_ψ) + diffusion (or MLP) action head (J_φ).

    Examples:
        gevrm train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5 --out runs/policy
        gevrm train policy --recipe recipes/calvin_abc_d/policy.yaml --data calvin_abc.h5 --set model.sa_lambda=0
        gevrm train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5 --val-data heldout.h5
        torchrun --nproc_per_node 2 -m gevrm_cli train policy --recipe recipes/minicalvin/policy.yaml --data mini.h5
        gevrm train policy --recipe recipes/calvin_abc_d/policy.yaml --dry-run --gpus 8
    """
    from gevrm_cli.config import load_config
    from gevrm_cli.train.policy import PolicyTrainConfig, train_policy

    _check_mode(
        dry_run, gpus, data, init=init, val_data=val_data, steps=steps, seed=seed, device=device,
        resume=resume, overwrite=overwrite,
    )  # fmt: skip
    fixed_train = {k: v for k, v in {"steps": steps, "seed": seed, "device": device}.items() if v is not None}
    cfg = load_config(
        PolicyTrainConfig,
        recipe,
        overrides,
        data=str(data) if data else None,
        init=str(init) if init else None,
        val_data=str(val_data) if val_data else None,
    )
    if dry_run:
        return _dry_run("policy", cfg, gpus, as_json)
    cfg = _apply_train(cfg, fixed_train, out_dir, resume, overwrite)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_policy(cfg, progress=bar)
    _render("gevrm train policy", result.summary(), as_json)


__all__ = ["app", "err"]
