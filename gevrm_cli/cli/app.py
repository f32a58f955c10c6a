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
from gevrm_cli.cli import help_format
from gevrm_cli.cli.console import err
from gevrm_cli.errors import GevrmError

help_format.install()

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


# One readable list, in pipeline order: (name, module, attribute, kind, help). Command modules
# import their heavy stages lazily, so `gevrm --help` stays fast.
COMMANDS: list[tuple[str, str, str, str, str | None]] = [
    ("demo", "demo", "demo", "command", "Run the whole pipeline on the embedded benchmark and write one report."),
    ("collect", "collect", "collect", "command", "Collect scripted-expert play data in the CALVIN-like scenes (CALVIN format)."),
    ("ingest", "ingest", "app", "group", "Convert CALVIN, Bridge, teleop or LeRobot data into one gevrm HDF5 file."),
    ("info", "info", "info", "command", "Summarise (and with --validate, check) a gevrm HDF5 dataset."),
    ("convert", "convert", "convert", "command", "Re-encode a dataset's cameras with another codec (e.g. plugin-free gzip)."),
    ("export", "export", "app", "group", "Write a gevrm dataset as a LeRobotDataset v3.0 folder."),
    ("train", "train", "app", "group", "Train the planner VAE, the planner DiT or the goal-guided policy."),
    ("encode", "encode", "encode", "command", "VAE-encode training clips once, for fast planner training."),
    ("generate", "generate", "generate", "command", "Sample goal videos with a trained planner into a generated-goals HDF5."),
    ("metrics", "metrics", "metrics", "command", "Score generated goals: FID, FVD, LPIPS, SSIM, PSNR (paper Table 1)."),
    ("eval", "eval", "eval_cmd", "command", "Evaluate a policy closed-loop on the CALVIN protocol, clean and perturbed."),
    ("serve", "serve", "serve", "command", "Serve a policy over a websocket with the openpi protocol (robots, remote evals)."),
    ("embed", "embed", "embed", "command", "Export a policy's state encodings z, ẑ of a dataset (for the t-SNE view)."),
    ("viz", "viz", "app", "group", "Visualise datasets, goals, t-SNE, perturbations and rollouts in rerun."),
    ("doctor", "doctor", "doctor", "command", "Check rendering, packages, devices, metric weights and calvin_env."),
]  # fmt: skip


def _register() -> None:
    import importlib

    for name, module, attr, kind, help_text in COMMANDS:
        obj = getattr(importlib.import_module(f"gevrm_cli.cli.{module}"), attr)
        if kind == "group":
            app.add_typer(obj, name=name, help=help_text)
        else:
            # The docstring (summary + Examples) is the command's help page; the short text is
            # its first line, so the table above documents it for readers of this file only.
            app.command(name)(obj)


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
    from gevrm_cli.children import arm_child

    arm_child()  # a stage of `gevrm demo`: end with the demo, taking our workers along
    sys.exit(run())
