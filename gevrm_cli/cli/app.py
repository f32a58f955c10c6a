"""The `gevrm` root command: one readable list of every command group.

gevrm --help
gevrm ingest calvin path/to/task_D_D/training --out calvin_d.h5
gevrm info calvin_d.h5 --validate
"""

from __future__ import annotations

import os
import sys
import traceback

import typer

from gevrm_cli import __version__
from gevrm_cli.cli.console import err
from gevrm_cli.errors import GevrmError

app = typer.Typer(
    name="gevrm",
    help="GEVRM toolkit: ingest robot data, train the video planner and goal-guided policy, "
    "score generated goals, and evaluate robustness on the CALVIN protocol.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    pretty_exceptions_show_locals=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)

_state = {"debug": False}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gevrm {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    _state["debug"] = debug or os.environ.get("GEVRM_DEBUG") == "1"


def _register() -> None:
    # Command modules import their heavy stages lazily, so `gevrm --help` stays fast.
    from gevrm_cli.cli import info, ingest

    app.add_typer(
        ingest.app, name="ingest", help="Convert CALVIN, Bridge or teleop data into one gevrm HDF5 file."
    )
    app.command("info", help="Summarise (and with --validate, check) a gevrm HDF5 dataset.")(info.info)
    from gevrm_cli.cli import doctor as doctor_cli
    from gevrm_cli.cli import eval as eval_cli

    app.command("eval")(eval_cli.eval_cmd)  # help and Examples come from the docstrings
    app.command("doctor")(doctor_cli.doctor)
    from gevrm_cli.cli import embed as embed_cli
    from gevrm_cli.cli import generate as generate_cli
    from gevrm_cli.cli import train as train_cli

    app.add_typer(
        train_cli.app, name="train", help="Train the planner VAE, the planner DiT or the goal-guided policy."
    )
    app.command("generate", help="Sample goal videos with a trained planner into a generated-goals HDF5.")(
        generate_cli.generate
    )
    from gevrm_cli.cli import encode as encode_cli

    app.command("encode", help="VAE-encode training clips once, for fast planner training.")(
        encode_cli.encode
    )
    app.command("embed", help="Export a policy's state encodings z, ẑ of a dataset (for the t-SNE view).")(
        embed_cli.embed
    )
    from gevrm_cli.cli import metrics as metrics_cli

    app.command("metrics", help="Score generated goals: FID, FVD, LPIPS, SSIM, PSNR (paper Table 1).")(
        metrics_cli.metrics
    )
    from gevrm_cli.cli import viz as viz_cli

    app.add_typer(
        viz_cli.app, name="viz", help="Visualise datasets, goals, t-SNE and perturbations in rerun."
    )
    from gevrm_cli.cli import collect as collect_cli

    app.command(
        "collect", help="Collect scripted-expert play data in the CALVIN-like scenes (CALVIN format)."
    )(collect_cli.collect)


_register()


def run(argv: list[str] | None = None) -> int:
    """Run the CLI; return the exit code. User errors → one line on stderr and code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("GEVRM_DEBUG") == "1"
    try:
        # standalone mode: Typer/Click handle usage errors (exit 2), --help and typer.Exit
        # themselves and end with SystemExit; our own errors propagate to the table below.
        app(args=argv, prog_name="gevrm", standalone_mode=True)
    except SystemExit as e:
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except GevrmError as e:
        if debug:
            traceback.print_exc()
        err.print(f"[red]error:[/red] {e}", highlight=False, markup=True, soft_wrap=True)
        return e.exit_code
    except KeyboardInterrupt:
        err.print("interrupted")
        return 130
    except Exception as e:
        if debug:
            traceback.print_exc()
        else:
            err.print(
                f"[red]error:[/red] internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
                highlight=False,
                soft_wrap=True,
            )
        return 1
    return 0


def main() -> None:
    sys.exit(run())
