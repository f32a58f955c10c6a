"""`gevrm collect`: scripted-expert play data from the embedded CALVIN-like scenes, in CALVIN's format.

Examples:
    gevrm collect --scenes A,B,C --episodes 50 --out data/play_abc --workers 2
    gevrm collect --scenes D --episodes 10 --out data/play_d --split validation
    gevrm collect --scenes A,B,C --episodes 50 --out data/play_abc --resume      # after an interruption
    gevrm collect --scenes D --episodes 5 --out data/play_d --hdf5    # also data/play_d/training.h5
    gevrm collect --scenes A --episodes 100 --mode chains --out data/chains_a --workers 2   # task demos
    gevrm collect --scenes A --episodes 100 --mode chains --action-noise 0.3 --out data/dart_a   # DART
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gevrm_cli.cli.console import kv_table, out, progress
from gevrm_cli.cli.options import JsonOpt, OverwriteOpt, ResumeOpt, SeedOpt, WorkersOpt
from gevrm_cli.locks import output_lock
from gevrm_cli.utils import to_json_text


def collect(
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder (the split goes to OUT/<split>).")
    ],
    scenes: Annotated[str, typer.Option("--scenes", help="Comma-separated scenes, e.g. A,B,C.")] = "A,B,C",
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, help="Play episodes per scene.")] = 10,
    tasks_per_episode: Annotated[
        int, typer.Option("--tasks-per-episode", min=1, help="Subtasks chained in one episode.")
    ] = 6,
    split: Annotated[
        str, typer.Option("--split", help="Split folder name: training or validation.")
    ] = "training",
    static_size: Annotated[int, typer.Option("--static-size", min=8, help="Static camera size (px).")] = 200,
    gripper_size: Annotated[int, typer.Option("--gripper-size", min=8, help="Wrist camera size (px).")] = 84,
    renderer: Annotated[str, typer.Option("--renderer", help="tiny (CPU) or egl.")] = "tiny",
    mode: Annotated[
        str,
        typer.Option(
            "--mode",
            help="play: long-horizon play (CALVIN-like training data); chains: episodes start from "
            "CALVIN's evaluation start states (task demos matched to evaluation).",
        ),
    ] = "play",
    action_noise: Annotated[
        float,
        typer.Option(
            "--action-noise",
            min=0.0,
            max=1.0,
            help="DART-style collection: Gaussian noise of this std (normalised relative-action units, "
            "1 = 2 cm / 0.05 rad) on each executed arm action; the expert's clean action is recorded.",
        ),
    ] = 0.0,
    labels: Annotated[
        str,
        typer.Option(
            "--labels",
            help="realised: actions are the pose reached at t+1; command: the pose the expert "
            "commanded (CALVIN's convention).",
        ),
    ] = "realised",
    hdf5: Annotated[
        bool, typer.Option("--hdf5", help="Also write the split as a gevrm HDF5 file, OUT/<split>.h5.")
    ] = False,
    workers: WorkersOpt = 0,
    seed: SeedOpt = 0,
    resume: ResumeOpt = False,
    overwrite: OverwriteOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Roll out scripted experts as long-horizon play and write a CALVIN split folder.

    Examples:
        gevrm collect --scenes A,B,C --episodes 50 --out data/play_abc --workers 2
    """
    from gevrm_cli.sim.collect import CollectConfig, collect_play

    cfg = CollectConfig(
        out=out_dir,
        scenes=tuple(s.strip() for s in scenes.split(",") if s.strip()),
        episodes=episodes,
        tasks_per_episode=tasks_per_episode,
        static_size=static_size,
        gripper_size=gripper_size,
        renderer=renderer,
        split=split,
        seed=seed,
        workers=workers,
        resume=resume,
        overwrite=overwrite,
        mode=mode,
        action_noise=action_noise,
        labels=labels,
    )
    with output_lock(out_dir):  # before --overwrite or --resume touch anything
        with progress("episodes", enabled=not as_json) as p:
            result = collect_play(cfg, progress=p)
        summary = result.as_dict()
        if hdf5:
            # through `gevrm ingest calvin` (its DatasetWriter): the HDF5 is exactly what ingesting the folder gives
            from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin

            h5 = out_dir / f"{split}.h5"
            with progress("frames", enabled=not as_json) as p:
                ing = ingest_calvin(
                    result.split_dir,
                    CalvinOptions(out=h5, overwrite=overwrite or resume, created_by="gevrm collect"),
                    progress=p,
                )
            summary["hdf5"] = ing.out
    if as_json:
        print(to_json_text(summary))
        return
    solved = sum(result.task_counts.values())
    tried = sum(result.task_attempts.values())
    rows = {
        "split": result.split_dir,
        "episodes": result.episodes,
        "frames": result.frames,
        "language windows": result.windows,
        "subtasks solved": f"{solved}/{tried} ({solved / max(tried, 1):.0%})",
        "scenes": ", ".join(f"{k} [{a}, {b}]" for k, (a, b) in result.scene_info.items()),
    }
    if result.resumed_episodes:
        rows["resumed episodes"] = result.resumed_episodes
    if hdf5:
        rows["hdf5"] = summary["hdf5"]
    out.print(kv_table("collect", rows))
