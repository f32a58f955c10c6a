"""`gevrm train`: train the planner's VAE, the planner's DiT, and the goal-guided policy.

gevrm train vae mini.h5 --recipe recipes/minicalvin/vae.yaml --out runs/vae
gevrm train planner mini.h5 --recipe recipes/minicalvin/planner.yaml --vae runs/vae --out runs/planner
torchrun --nproc_per_node 2 -m gevrm_cli train planner DATA --recipe ... --vae ...

Each option that sets a config field takes its help from that field's docstring (cli/fieldhelp.py), and
defaults to None so that a recipe's (or --set's) value survives an option the user did not type.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Optional, TypeVar

import typer

from gevrm_cli.cli.console import err, kv_table, out, progress
from gevrm_cli.cli.fieldhelp import field_help
from gevrm_cli.cli.options import JsonOpt, RecipeOpt, SetOpt, positional
from gevrm_cli.locks import output_lock
from gevrm_cli.utils import to_json_text

T = TypeVar("T")

app = typer.Typer(no_args_is_help=True, help="Train the planner VAE, the planner DiT or the policy.")

# The stage configs, named by module so that building the help imports no torch (fieldhelp reads source).
TRAIN = "gevrm_cli.train.config:TrainConfig"
VAE = "gevrm_cli.train.vae:VAETrainConfig"
PLANNER = "gevrm_cli.train.planner:PlannerTrainConfig"
POLICY = "gevrm_cli.train.policy:PolicyTrainConfig"


def _doc(cls: str, name: str) -> str:
    """Option help = the config field's docstring (written once, there)."""
    return field_help(cls, name)


TrainSeedOpt = Annotated[Optional[int], typer.Option("--seed", help=_doc(TRAIN, "seed"))]
TrainDeviceOpt = Annotated[Optional[str], typer.Option("--device", help=_doc(TRAIN, "device"))]
StepsOpt = Annotated[Optional[int], typer.Option("--steps", help=_doc(TRAIN, "steps"))]
ResumeTrainOpt = Annotated[bool, typer.Option("--resume", help=_doc(TRAIN, "resume"))]
OverwriteTrainOpt = Annotated[bool, typer.Option("--overwrite", help=_doc(TRAIN, "overwrite"))]
# --data was the only spelling before DATA became positional; kept hidden so scripts keep working.
DataAliasOpt = Annotated[Optional[Path], typer.Option("--data", hidden=True, help="Same as DATA.")]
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


def _out_opt(stage: str) -> Any:
    """--out: TrainConfig.out's doc; without it (or train.out in the recipe) a run writes runs/<stage>."""
    return typer.Option(
        "--out", "-o", help=_doc(TRAIN, "out"), show_default=f"the recipe's train.out, else runs/{stage}"
    )


def _check_mode(dry_run: bool, gpus: int, data: Optional[Path], **run_only: object) -> None:
    """A dry run reads only the recipe, so options it would ignore are refused; --gpus only sizes one."""
    from gevrm_cli.errors import ConfigError

    if not dry_run:
        if gpus != 1:
            raise ConfigError("--gpus", gpus, "only sizes a --dry-run estimate (torchrun sets the processes)")
        return
    for name, value in {"data": data, **run_only}.items():
        if value not in (None, False):
            flag = "--" + {"vae_ckpt": "vae"}.get(name, name).replace("_", "-")
            raise ConfigError(flag, value, "a --dry-run reads only the recipe (and --set): drop it")


def _typed_train(
    out_dir: Optional[Path], steps: Optional[int], seed: Optional[int], device: Optional[str], resume: bool,
    overwrite: bool,
) -> dict[str, Any]:  # fmt: skip
    """The `train:` values typed on the command line; the recipe (or --set) keeps all the others."""
    from gevrm_cli.errors import ConfigError

    if resume and overwrite:
        raise ConfigError("--resume", True, "cannot be combined with --overwrite")
    typed = {"out": str(out_dir) if out_dir is not None else None, "steps": steps, "seed": seed}
    typed |= {"device": device, "resume": resume or None, "overwrite": overwrite or None}
    return {k: v for k, v in typed.items() if v is not None}


def _stage_out(stage: str) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """load_config's normalize: with no train.out from the recipe or --set, a run writes runs/<stage>."""

    def normalize(data: dict[str, Any]) -> dict[str, Any]:
        train = data.get("train", {})
        if isinstance(train, dict) and "out" not in train:
            return {**data, "train": {**train, "out": f"runs/{stage}"}}
        return data

    return normalize


def _load(
    cls: type[T], stage: str, recipe: Optional[Path], overrides: Optional[list[str]], train: dict[str, Any],
    dry_run: bool = False, **paths: Optional[Path],
) -> T:  # fmt: skip
    """Recipe, then --set, then the typed options; a training run needs a dataset from one of them."""
    from gevrm_cli.config import load_config
    from gevrm_cli.errors import ConfigError

    given = {k: str(v) if v is not None else None for k, v in paths.items()}
    cfg = load_config(cls, recipe, overrides, normalize=_stage_out(stage), train=train or None, **given)
    if dry_run:  # the recipe's architecture and shapes only (_check_mode refused the run's inputs)
        return cfg
    if not cfg.data:  # type: ignore[attr-defined]
        where = f"gevrm train {stage} DATA (or --data, or data: in the recipe)"
        hint = "" if stage == "vae" else "; or pass --dry-run to estimate memory"
        raise ConfigError("DATA", None, f"a dataset is required: {where}{hint}")
    # Refuses a global_batch_size that cannot split over the processes.
    cfg.train.batch_line(int(os.environ.get("WORLD_SIZE", "1")))  # type: ignore[attr-defined]
    return cfg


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
    data: Annotated[Optional[Path], typer.Argument(help=_doc(VAE, "data"))] = None,
    data_opt: DataAliasOpt = None,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: Annotated[Optional[Path], _out_opt("vae")] = None,
    init: Annotated[Optional[Path], typer.Option("--init", help=_doc(VAE, "init"))] = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeTrainOpt = False,
    overwrite: OverwriteTrainOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Train (or fine-tune with --init) the planner's VAE pair: reconstruction + KL.

    Examples:
        gevrm train vae mini.h5 --recipe recipes/minicalvin/vae.yaml --out runs/vae
        gevrm train vae calvin_abc.h5 --recipe recipes/calvin_abc_d/vae.yaml --set train.steps=30000
    """
    from gevrm_cli.train.vae import VAETrainConfig, train_vae

    data = positional(data, data_opt, "DATA", "--data")
    train = _typed_train(out_dir, steps, seed, device, resume, overwrite)
    cfg = _load(VAETrainConfig, "vae", recipe, overrides, train, data=data, init=init)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_vae(cfg, progress=bar)
    _render("gevrm train vae", result.summary(), as_json)


@app.command("planner")
def planner(
    data: Annotated[Optional[Path], typer.Argument(help=_doc(PLANNER, "data"))] = None,
    data_opt: DataAliasOpt = None,
    vae_ckpt: Annotated[Optional[Path], typer.Option("--vae", help=_doc(PLANNER, "vae"))] = None,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: Annotated[Optional[Path], _out_opt("planner")] = None,
    init: Annotated[Optional[Path], typer.Option("--init", help=_doc(PLANNER, "init"))] = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeTrainOpt = False,
    overwrite: OverwriteTrainOpt = False,
    dry_run: DryRunOpt = False,
    gpus: GpusOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Train the behavior planner (text- and frame-conditioned video DiT) with the rectified-flow loss.

    Examples:
        gevrm train planner mini.h5 --recipe recipes/minicalvin/planner.yaml --vae runs/vae --out runs/planner
        gevrm train planner calvin_abc.h5 --recipe recipes/calvin_abc_d/planner.yaml --vae runs/vae \\
            --set train.sharding=fsdp
        gevrm train planner mini_latents.h5 --recipe recipes/minicalvin/planner.yaml   # `gevrm encode` latents
        gevrm train planner --recipe recipes/calvin_abc_d/planner.yaml --dry-run --gpus 8
    """
    from gevrm_cli.train.planner import PlannerTrainConfig, train_planner

    data = positional(data, data_opt, "DATA", "--data")
    _check_mode(
        dry_run, gpus, data, vae_ckpt=vae_ckpt, init=init, steps=steps, seed=seed, device=device,
        resume=resume, overwrite=overwrite,
    )  # fmt: skip
    train = _typed_train(out_dir, steps, seed, device, resume, overwrite)
    cfg = _load(
        PlannerTrainConfig, "planner", recipe, overrides, train, dry_run, data=data, vae=vae_ckpt, init=init
    )
    if dry_run:
        return _dry_run("planner", cfg, gpus, as_json)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_planner(cfg, progress=bar)
    _render("gevrm train planner", result.summary(), as_json)


def _say_batch(train) -> None:
    """train.batch_size is per process: say what one optimizer step sees (once the output is ours)."""
    if _main():
        err.print(train.batch_line(int(os.environ.get("WORLD_SIZE", "1"))), soft_wrap=True)


# --- policy ----------------------------------------------------------------------------------


@app.command("policy")
def policy(
    data: Annotated[Optional[Path], typer.Argument(help=_doc(POLICY, "data"))] = None,
    data_opt: DataAliasOpt = None,
    recipe: RecipeOpt = None,
    overrides: SetOpt = None,
    out_dir: Annotated[Optional[Path], _out_opt("policy")] = None,
    init: Annotated[Optional[Path], typer.Option("--init", help=_doc(POLICY, "init"))] = None,
    val_data: Annotated[Optional[Path], typer.Option("--val-data", help=_doc(POLICY, "val_data"))] = None,
    steps: StepsOpt = None,
    seed: TrainSeedOpt = None,
    device: TrainDeviceOpt = None,
    resume: ResumeTrainOpt = False,
    overwrite: OverwriteTrainOpt = False,
    dry_run: DryRunOpt = False,
    gpus: GpusOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Train the goal-guided policy: state alignment (J_ψ) + diffusion (or MLP) action head (J_φ).

    Examples:
        gevrm train policy mini.h5 --recipe recipes/minicalvin/policy.yaml --out runs/policy
        gevrm train policy calvin_abc.h5 --recipe recipes/calvin_abc_d/policy.yaml --set model.sa_lambda=0
        gevrm train policy mini.h5 --recipe recipes/minicalvin/policy.yaml --val-data heldout.h5
        torchrun --nproc_per_node 2 -m gevrm_cli train policy mini.h5 --recipe recipes/minicalvin/policy.yaml
        gevrm train policy --recipe recipes/calvin_abc_d/policy.yaml --dry-run --gpus 8
    """
    from gevrm_cli.train.policy import PolicyTrainConfig, train_policy

    data = positional(data, data_opt, "DATA", "--data")
    _check_mode(
        dry_run, gpus, data, init=init, val_data=val_data, steps=steps, seed=seed, device=device,
        resume=resume, overwrite=overwrite,
    )  # fmt: skip
    train = _typed_train(out_dir, steps, seed, device, resume, overwrite)
    paths = {"data": data, "init": init, "val_data": val_data}
    cfg = _load(PolicyTrainConfig, "policy", recipe, overrides, train, dry_run, **paths)
    if dry_run:
        return _dry_run("policy", cfg, gpus, as_json)
    # Rank 0 locks the run folder before --overwrite deletes or --resume reads anything.
    with output_lock(cfg.train.out), progress("step", enabled=not as_json and _main()) as bar:
        _say_batch(cfg.train)
        result = train_policy(cfg, progress=bar)
    _render("gevrm train policy", result.summary(), as_json)


__all__ = ["app", "err"]
