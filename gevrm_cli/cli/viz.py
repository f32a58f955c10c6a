"""`gevrm viz`: look at datasets, generated goals, t-SNE of state encodings and perturbations in rerun.

gevrm viz dataset calvin_d.h5 --episode 3 --max-frames 2000 --save runs/viz/ep3.rrd
gevrm viz goals runs/generate/goals.h5 --png runs/viz/png
gevrm viz tsne runs/emb_sa.npz runs/emb_nosa.npz --label SA --label no-SA
gevrm viz perturb calvin_d.h5 --seed 0 --serve
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from gevrm_cli.cli.console import err, human_bytes, kv_table, out, progress
from gevrm_cli.cli.options import DataArg, JsonOpt, SeedOpt, positional
from gevrm_cli.errors import ConfigError
from gevrm_cli.viz.sinks import DEFAULT_GRPC_PORT, LOOPBACK

app = typer.Typer(
    no_args_is_help=True,
    help="Visualise datasets, goals, embeddings and perturbations in rerun (or as PNG).",
    context_settings={"help_option_names": ["-h", "--help"]},
)

# ---------------------------------------------------------------- shared sink options
SaveOpt = Annotated[
    Optional[Path],
    typer.Option("--save", help="Write the recording to this .rrd (default without a display: under --out)."),
]
ServeOpt = Annotated[
    bool, typer.Option("--serve", help="Serve over gRPC; view with `rerun rerun+http://HOST:PORT/proxy`.")
]
BindOpt = Annotated[
    str, typer.Option("--bind", help="Address --serve binds (127.0.0.1; 0.0.0.0 exposes it to the network).")
]
PortOpt = Annotated[int, typer.Option("--port", help="gRPC port for --serve/--spawn.")]
ConnectOpt = Annotated[
    Optional[str],
    typer.Option("--connect", help="Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy."),
]
SpawnOpt = Annotated[bool, typer.Option("--spawn", help="Start a native rerun viewer (needs a display).")]
VizOutOpt = Annotated[
    Path, typer.Option("--out", "-o", help="Folder for the default .rrd and the JSON summary.")
]
PngOpt = Annotated[Optional[Path], typer.Option("--png", help="Also write static PNG images to this folder.")]


def _sinks(
    save: Path | None, serve: bool, bind: str, port: int, connect: str | None, spawn: bool, default: Path
) -> Any:
    from gevrm_cli.viz.sinks import SinkOptions, resolve

    if serve and spawn:
        raise ConfigError(
            "--serve/--spawn", "both", "choose one: --spawn starts its own viewer server on --port"
        )
    return resolve(
        SinkOptions(save=save, serve=serve, bind=bind, port=port, connect=connect, spawn=spawn), default
    )


def _finish(name: str, opts: Any, summary: dict[str, Any], out_dir: Path, t0: float, as_json: bool) -> None:
    """Summary table (stdout) and the same numbers as JSON beside the .rrd (or in --out)."""
    from gevrm_cli.utils import to_json_text, write_json
    from gevrm_cli.viz.sinks import serve_url

    summary = {"command": f"viz {name}", **summary, "log_seconds": round(time.perf_counter() - t0, 3)}
    if opts.save is not None:
        summary["rrd"] = str(opts.save)
    if opts.serve:
        summary["serving"] = serve_url(opts)
    if opts.connect:
        summary["connected"] = opts.connect
    json_path = (
        Path(opts.save).with_suffix(".json") if opts.save is not None else out_dir / f"viz_{name}.json"
    )
    summary["json"] = str(json_path)
    if as_json:
        typer.echo(to_json_text(summary))
    else:
        out.print(kv_table(f"gevrm viz {name}", summary))
    write_json(json_path, summary)


def _size(opts: Any, summary: dict[str, Any]) -> None:
    if opts.save is not None and Path(opts.save).exists():
        n = Path(opts.save).stat().st_size
        summary["rrd_bytes"] = n
        summary["rrd_size"] = human_bytes(n)


def _serve_wait(opts: Any, rec: Any) -> None:
    from gevrm_cli.viz.sinks import serve_url, wait_while_serving

    if opts.serve:
        err.print(f"serving at {serve_url(opts)} — view with `rerun {serve_url(opts)}`; Ctrl-C to stop")
        wait_while_serving(rec, opts)


# ---------------------------------------------------------------- commands
@app.command("dataset")
def dataset_cmd(
    data: DataArg,
    episode: Annotated[
        Optional[int], typer.Option("--episode", "-e", help="Episode index (default 0).")
    ] = None,
    task: Annotated[
        Optional[str], typer.Option("--task", help="Show the language windows of this task.")
    ] = None,
    max_frames: Annotated[
        Optional[int], typer.Option("--max-frames", min=1, help="At most K frames per segment.")
    ] = None,
    max_segments: Annotated[
        int, typer.Option("--max-segments", min=1, help="Windows shown with --task.")
    ] = 8,
    camera: Annotated[
        Optional[list[str]], typer.Option("--camera", help="Cameras to show (default all).")
    ] = None,
    jpeg_quality: Annotated[int, typer.Option("--jpeg-quality", min=1, max=100, help="JPEG quality.")] = 85,
    save: SaveOpt = None,
    serve: ServeOpt = False,
    bind: BindOpt = LOOPBACK,
    port: PortOpt = DEFAULT_GRPC_PORT,
    connect: ConnectOpt = None,
    spawn: SpawnOpt = False,
    out_dir: VizOutOpt = Path("runs/viz"),
    as_json: JsonOpt = False,
) -> None:
    """Cameras, actions, robot state and language windows of one episode (or one task's windows).

    Examples:
        gevrm viz dataset calvin_d.h5 --episode 3
        gevrm viz dataset calvin_d.h5 --task open_drawer --max-segments 4 --save runs/viz/drawer.rrd
        gevrm viz dataset bridge.h5 --episode 0 --serve --bind 0.0.0.0
    """
    from gevrm_cli.data.reader import open_dataset
    from gevrm_cli.viz.blueprint import dataset_blueprint
    from gevrm_cli.viz.dataset import log_dataset, lowdim_groups, select_segments
    from gevrm_cli.viz.sinks import open_recording

    with open_dataset(data) as ds:
        segs = select_segments(
            ds, episode=episode, task=task, max_frames=max_frames, max_segments=max_segments
        )
        label = f"episode_{segs[0].episode}" if task is None else task
        opts = _sinks(save, serve, bind, port, connect, spawn, out_dir / f"dataset_{data.stem}_{label}.rrd")
        cams = list(camera) if camera else list(ds.cameras)
        bp = dataset_blueprint([s.name for s in segs], cams, list(lowdim_groups(list(ds.keys))))
        t0 = time.perf_counter()
        with open_recording(
            "gevrm-viz-dataset", opts, recording_name=f"{data.name} {label}", blueprint=bp
        ) as rec:
            with progress("frame", enabled=not as_json) as bar:
                summary = log_dataset(rec, ds, segs, cameras=cams, jpeg_quality=jpeg_quality, progress=bar)
            _serve_wait(opts, rec)
    _size(opts, summary)
    _finish("dataset", opts, summary, out_dir, t0, as_json)


@app.command("goals")
def goals_cmd(
    generated: Annotated[Path, typer.Argument(help="Generated-goals HDF5 (from `gevrm generate`).")],
    sample: Annotated[
        Optional[list[int]], typer.Option("--sample", help="Sample index (repeatable).")
    ] = None,
    max_samples: Annotated[int, typer.Option("--max-samples", min=1, help="Show the first N samples.")] = 16,
    metrics: Annotated[
        bool, typer.Option("--metrics/--no-metrics", help="Per-frame PSNR/SSIM series.")
    ] = True,
    png: PngOpt = None,
    save: SaveOpt = None,
    serve: ServeOpt = False,
    bind: BindOpt = LOOPBACK,
    port: PortOpt = DEFAULT_GRPC_PORT,
    connect: ConnectOpt = None,
    spawn: SpawnOpt = False,
    out_dir: VizOutOpt = Path("runs/viz"),
    as_json: JsonOpt = False,
) -> None:
    """Generated goal videos beside the ground truth, with the instruction and per-frame PSNR/SSIM.

    Examples:
        gevrm viz goals runs/generate/goals.h5
        gevrm viz goals runs/generate/goals.h5 --sample 0 --sample 7 --png runs/viz/png
    """
    from gevrm_cli.viz.blueprint import goals_blueprint
    from gevrm_cli.viz.goals import goals_png, log_goals, read_generated, select_samples
    from gevrm_cli.viz.sinks import open_recording

    gen = read_generated(generated)
    try:
        idx = select_samples(gen.n, sample, max_samples)
        opts = _sinks(save, serve, bind, port, connect, spawn, out_dir / f"goals_{generated.stem}.rrd")
        bp = goals_blueprint([f"sample_{i}" for i in idx], with_metrics=metrics)
        t0 = time.perf_counter()
        with open_recording("gevrm-viz-goals", opts, recording_name=generated.name, blueprint=bp) as rec:
            with progress("sample", enabled=not as_json) as bar:
                summary = log_goals(rec, gen, idx, metrics=metrics, progress=bar)
            _serve_wait(opts, rec)
        if png is not None:
            summary["png"] = str(goals_png(gen, idx, png / f"goals_{generated.stem}.png"))
    finally:
        gen.close()
    _size(opts, summary)
    _finish("goals", opts, summary, out_dir, t0, as_json)


def _policy_embeddings(
    ckpt: Path, data: Path, max_points: int, seed: int, perturb: str | None, tmp: Path
) -> Path:
    """Run `gevrm embed`'s library function into a temporary file (cli → train, cli → viz)."""
    import dataclasses

    from gevrm_cli.train.embed import EmbedConfig, export_embeddings

    fields = {f.name for f in dataclasses.fields(EmbedConfig)}
    extra: dict[str, Any] = {}
    if perturb is not None:
        if "perturb" not in fields:
            raise ConfigError(
                "--perturb",
                perturb,
                "this gevrm's embed stage cannot perturb its inputs yet; export perturbed embeddings another way "
                "and pass them as EMBEDDINGS files",
            )
        extra["perturb"] = perturb
    path = (
        tmp
        / f"{ckpt.parent.parent.name if ckpt.name == 'last' else ckpt.name}_{len(list(tmp.iterdir()))}.npz"
    )
    cfg = EmbedConfig(
        checkpoint=str(ckpt),
        data=str(data),
        out=str(path),
        max_samples=max(1, max_points // 2),
        seed=seed,
        **extra,
    )
    with progress("frame") as bar:
        export_embeddings(cfg, progress=bar)
    return path


@app.command("tsne")
def tsne_cmd(
    embeddings: Annotated[
        Optional[list[Path]],
        typer.Argument(help="Embeddings files from `gevrm embed`, one view each.", show_default=False),
    ] = None,
    policy: Annotated[
        Optional[Path], typer.Option("--policy", help="Policy checkpoint (e.g. with SA).")
    ] = None,
    compare: Annotated[
        Optional[Path], typer.Option("--compare", help="A second checkpoint (e.g. without SA).")
    ] = None,
    data: Annotated[
        Optional[Path], typer.Option("--data", help="Dataset to embed with --policy/--compare.")
    ] = None,
    # --embeddings was the only spelling before EMBEDDINGS became positional; kept hidden for scripts.
    embeddings_opt: Annotated[
        Optional[list[Path]],
        typer.Option("--embeddings", hidden=True, help="Same as EMBEDDINGS (repeatable)."),
    ] = None,
    label: Annotated[
        Optional[list[str]], typer.Option("--label", help="View name per input, in order.")
    ] = None,
    perturb: Annotated[
        Optional[str], typer.Option("--perturb", help="Perturb inputs before embedding (noise, ...).")
    ] = None,
    max_points: Annotated[
        int,
        typer.Option("--max-points", min=4, help="Points per view (current + goal)."),
    ] = 1000,
    perplexity: Annotated[float, typer.Option("--perplexity", min=1.0, help="t-SNE perplexity.")] = 30.0,
    iters: Annotated[int, typer.Option("--iters", min=1, help="t-SNE gradient steps.")] = 1000,
    method: Annotated[
        str,
        typer.Option(
            "--method",
            help="t-SNE method: auto (exact in torch below 3000 points, openTSNE Barnes-Hut below "
            "10 000, FFT above), exact (the numpy reference), torch, bh or fft.",
        ),
    ] = "auto",
    png: PngOpt = None,
    save: SaveOpt = None,
    serve: ServeOpt = False,
    bind: BindOpt = LOOPBACK,
    port: PortOpt = DEFAULT_GRPC_PORT,
    connect: ConnectOpt = None,
    spawn: SpawnOpt = False,
    seed: SeedOpt = 0,
    out_dir: VizOutOpt = Path("runs/viz"),
    as_json: JsonOpt = False,
) -> None:
    """t-SNE of current (z) and goal (ẑ) state encodings, coloured by task and by time; one view per checkpoint.

    Examples:
        gevrm viz tsne --policy runs/sa/checkpoints/last --compare runs/nosa/checkpoints/last --data calvin_d.h5
        gevrm viz tsne emb_sa.npz emb_nosa.npz --label SA --label no-SA --png runs/viz
    """
    import tempfile

    import numpy as np

    from gevrm_cli.viz.blueprint import tsne_blueprint
    from gevrm_cli.viz.embeddings import embed_2d, load_embeddings, log_tsne, subsample, tsne_png
    from gevrm_cli.viz.sinks import open_recording
    from gevrm_cli.viz.tsne import TSNEConfig, resolve_method

    ckpts = [p for p in (policy, compare) if p is not None]
    files = list(positional(embeddings, embeddings_opt, "EMBEDDINGS", "--embeddings") or [])
    if not ckpts and not files:
        raise ConfigError("EMBEDDINGS/--policy", None, "give embeddings files or a checkpoint (with --data)")
    if ckpts and data is None:
        raise ConfigError("--data", None, "needed with --policy/--compare (the frames to embed)")
    if compare is not None and policy is None:
        raise ConfigError("--compare", str(compare), "needs --policy as well")
    names = [*(["policy", "compare"][: len(ckpts)]), *(f.stem for f in files)]
    if label:
        if len(label) != len(names):
            raise ConfigError("--label", label, f"give one label per input ({len(names)})")
        names = list(label)
    if len(set(names)) != len(names):
        raise ConfigError("--label", names, "view names must be unique (use --label)")
    if perturb is not None and not ckpts:
        raise ConfigError(
            "--perturb", perturb, "applies when embedding with --policy; files are used as they are"
        )
    cfg = TSNEConfig(perplexity=perplexity, n_iter=iters, seed=seed, method=method)
    opts = _sinks(save, serve, bind, port, connect, spawn, out_dir / f"tsne_{'_vs_'.join(names)}.rrd")
    t0 = time.perf_counter()
    layouts = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = [_policy_embeddings(c, data, max_points, seed, perturb, Path(tmp)) for c in ckpts] + files  # type: ignore[arg-type]
        rng = np.random.default_rng(seed)
        for name, p in zip(names, paths):
            emb = load_embeddings(p)
            per = max_points // (2 if emb.z_goal is not None else 1)
            emb = emb.subset(subsample(len(emb), per, rng))
            with progress("step", enabled=not as_json) as bar:
                bar.log(f"t-SNE {name}: {len(emb)} samples")
                layouts[name] = embed_2d(emb, cfg, progress=bar)
    with open_recording(
        "gevrm-viz-tsne", opts, recording_name=" vs ".join(names), blueprint=tsne_blueprint(names)
    ) as rec:
        summary = log_tsne(rec, layouts)
        _serve_wait(opts, rec)
    for name, lay in layouts.items():  # the method each view ran with ("auto" picks by size)
        points = len(lay.current) + (0 if lay.goal is None else len(lay.goal))
        summary[f"{name}/method"] = resolve_method(method, points)
    if png is not None:
        summary["png"] = str(tsne_png(layouts, png / f"tsne_{'_vs_'.join(names)}.png"))
    _size(opts, summary)
    _finish("tsne", opts, summary, out_dir, t0, as_json)


@app.command("perturb")
def perturb_cmd(
    source: Annotated[Path, typer.Argument(help="An image (png/jpg) or a gevrm HDF5 dataset.")],
    count: Annotated[int, typer.Option("--count", "-n", min=1, help="Frames sampled from a dataset.")] = 8,
    camera: Annotated[
        Optional[str], typer.Option("--camera", help="Dataset camera (default rgb_static).")
    ] = None,
    kind: Annotated[
        Optional[list[str]], typer.Option("--kind", help="Perturbation(s) to show (default all five).")
    ] = None,
    png: PngOpt = None,
    save: SaveOpt = None,
    serve: ServeOpt = False,
    bind: BindOpt = LOOPBACK,
    port: PortOpt = DEFAULT_GRPC_PORT,
    connect: ConnectOpt = None,
    spawn: SpawnOpt = False,
    seed: SeedOpt = 0,
    out_dir: VizOutOpt = Path("runs/viz"),
    as_json: JsonOpt = False,
) -> None:
    """Each evaluation perturbation (shift, rotation, color, occlusion, noise) applied to sample frames.

    Examples:
        gevrm viz perturb calvin_d.h5 --count 8 --seed 0
        gevrm viz perturb frame.png --kind noise --kind occlusion --png runs/viz
    """
    from gevrm_cli.viz.blueprint import perturb_blueprint
    from gevrm_cli.viz.perturb import load_frames, log_perturbations, perturb_all, perturb_png
    from gevrm_cli.viz.sinks import open_recording

    frames = load_frames(source, camera, count, seed)
    perturbed = perturb_all(frames, seed, kinds=kind)
    opts = _sinks(save, serve, bind, port, connect, spawn, out_dir / f"perturb_{source.stem}.rrd")
    t0 = time.perf_counter()
    with open_recording(
        "gevrm-viz-perturb", opts, recording_name=source.name, blueprint=perturb_blueprint(list(perturbed))
    ) as rec:
        summary = log_perturbations(rec, frames, perturbed)
        _serve_wait(opts, rec)
    if png is not None:
        summary["png"] = str(perturb_png(frames, perturbed, png / f"perturb_{source.stem}.png"))
    _size(opts, summary)
    _finish("perturb", opts, summary, out_dir, t0, as_json)


@app.command("profile")
def profile_cmd(
    results: Annotated[
        list[Path],
        typer.Argument(
            help="results.json files (or their run folders) of `gevrm eval --perturb profile` runs."
        ),
    ],
    label: Annotated[
        Optional[list[str]],
        typer.Option("--label", help="Column name per run (default: the run folder's name)."),
    ] = None,
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Folder for profile.md and profile.json.")
    ] = Path("runs/viz"),
    as_json: JsonOpt = False,
) -> None:
    """Several robustness profiles side by side: success@1 per axis and severity, one column per run.

    Examples:
        gevrm viz profile runs/prof_expert runs/prof_state runs/prof_visual --label expert --label state --label visual
    """
    from gevrm_cli.evaluation.compare import side_by_side, side_by_side_markdown
    from gevrm_cli.evaluation.robustness import load_reference
    from gevrm_cli.utils import atomic_path, to_json_text, write_json

    reports = [load_reference(p, "gevrm viz profile") for p in results]
    names = list(label) if label else [Path(r["_path"]).parent.name for r in reports]
    side = side_by_side(reports, names)
    text = side_by_side_markdown(side)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "profile.md") as tmp:
        tmp.write_text(text)
    side["markdown"] = str(out_dir / "profile.md")
    side["json"] = str(write_json(out_dir / "profile.json", side))
    typer.echo(to_json_text(side) if as_json else text)  # raw: a console would wrap the table rows
