"""`gevrm doctor`: what works on this machine (rendering, packages, devices, weights, calvin_env).

gevrm doctor
gevrm doctor --require egl,calvin --weights-dir ~/weights
gevrm doctor --json
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from gevrm_cli.cli.console import c_stdout_to_stderr, err, out
from gevrm_cli.cli.options import JsonOpt

# File names from docs/metrics.md §5 (what each metric's reference implementation downloads).
METRIC_WEIGHTS: dict[str, list[tuple[str, str]]] = {
    "fid": [
        ("pt_inception-2015-12-05-6726825d.pth", "https://github.com/mseitzer/pytorch-fid/releases/download/fid_weights/pt_inception-2015-12-05-6726825d.pth"),
        ("weights-inception-2015-12-05-6726825d.pth", "https://github.com/toshas/torch-fidelity/releases/download/v0.2.0/weights-inception-2015-12-05-6726825d.pth"),
        ("inception-2015-12-05.pt", "https://nvlabs-fi-cdn.nvidia.com/stylegan2-ada-pytorch/pretrained/metrics/inception-2015-12-05.pt"),
    ],
    "fvd": [
        ("i3d_torchscript.pt", "https://www.dropbox.com/s/ge9e5ujwgetktms/i3d_torchscript.pt?dl=1"),
        ("i3d_pretrained_400.pt", "Google Drive id 1mQK8KD8G6UWRa5t87SRMm5PVXtlpneJT"),
    ],
    "lpips": [
        ("alexnet-owt-7be5be79.pth", "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth"),
        ("vgg16-397923af.pth", "https://download.pytorch.org/models/vgg16-397923af.pth"),
        ("squeezenet1_1-b8a52dc0.pth", "https://download.pytorch.org/models/squeezenet1_1-b8a52dc0.pth"),
    ],
}  # fmt: skip
REQUIREMENTS = ("tiny", "egl", "calvin", "torch", "cuda", "rerun", "fid", "fvd", "lpips")


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def check_packages() -> dict[str, Any]:
    return {
        name: _version(dist)
        for name, dist in (
            ("gevrm", "gevrm"), ("pybullet", "pybullet"), ("rerun", "rerun-sdk"), ("torch", "torch"),
            ("numpy", "numpy"), ("opencv", "opencv-python-headless"), ("h5py", "h5py"),
        )
    }  # fmt: skip


def check_render(renderer: str, frames: int = 3) -> dict[str, Any]:
    """Build the builtin env headless with ``renderer`` and time a static + gripper frame."""
    try:
        from gevrm_cli.sim.env import TabletopEnv

        env = TabletopEnv(static_size=200, gripper_size=84, renderer=renderer)
        try:
            env.reset()
            used = env.renderer
            t0 = time.perf_counter()
            for _ in range(frames):
                env.render_static()
            static_ms = (time.perf_counter() - t0) / frames * 1e3
            t0 = time.perf_counter()
            for _ in range(frames):
                env.render_gripper()
            gripper_ms = (time.perf_counter() - t0) / frames * 1e3
        finally:
            env.close()
    except Exception as e:
        return {"ok": False, "error": f"{type(e).__name__}: {e}"}
    ok = used == renderer
    res: dict[str, Any] = {
        "ok": ok,
        "used": used,
        "static_ms": round(static_ms, 1),
        "gripper_ms": round(gripper_ms, 1),
    }
    if not ok:
        res["error"] = f"asked for {renderer}, pybullet fell back to {used}"
    return res


def check_torch() -> dict[str, Any]:
    try:
        import torch
    except Exception as e:
        return {"ok": False, "error": f"{type(e).__name__}: {e}"}
    cuda = torch.cuda.is_available()
    devices = ["cpu"] + [
        f"cuda:{i} ({torch.cuda.get_device_name(i)})" for i in range(torch.cuda.device_count())
    ]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        devices.append("mps")
    return {"ok": True, "threads": torch.get_num_threads(), "cuda": cuda, "devices": devices}


def weight_dirs(weights_dir: Path | None) -> list[Path]:
    dirs = [weights_dir] if weights_dir else []
    try:
        import torch

        dirs.append(Path(torch.hub.get_dir()) / "checkpoints")
    except Exception:
        pass
    home = Path.home()
    dirs += [
        home / ".cache/torch/hub/checkpoints",
        Path(os.environ.get("DNNLIB_CACHE_DIR", home / ".cache/dnnlib")) / "downloads",
        home / ".cache/videogpt",
        Path("/tmp"),  # clean-fid's hard-coded folder
    ]
    seen: list[Path] = []
    for d in dirs:
        if d is not None and d not in seen:
            seen.append(d)
    return seen


def check_weights(weights_dir: Path | None) -> dict[str, Any]:
    dirs = weight_dirs(weights_dir)
    res: dict[str, Any] = {"searched": [str(d) for d in dirs]}
    for metric, files in METRIC_WEIGHTS.items():
        found, missing = {}, []
        for name, url in files:
            hit = next((d / name for d in dirs if (d / name).is_file()), None)
            if hit is None and name == "i3d_torchscript.pt":  # dnnlib names it <md5(url)>_i3d_torchscript.pt
                hit = next((p for d in dirs if d.is_dir() for p in d.glob("*_i3d_torchscript.pt")), None)
            if hit is not None:
                found[name] = str(hit)
            else:
                missing.append({"file": name, "url": url})
        res[metric] = {"ok": bool(found), "found": found, "missing": missing}
    return res


def check_calvin(calvin_python: Path | None, calvin_root: Path | None = None) -> dict[str, Any]:
    """Build a calvin_env env (importing is not enough: e.g. a non-git copy fails only at construction)
    in this Python when it has calvin_env, and in ``calvin_python``; each failure is one line."""
    from gevrm_cli.evaluation.envs.calvin import probe

    res: dict[str, Any] = {"in_process": False}
    if importlib.util.find_spec("calvin_env") is not None:
        r = probe(sys.executable, calvin_root)
        res["in_process"] = r["ok"]
        res.update({"describe": r["describe"]} if r["ok"] else {"error": r["error"]})
    if calvin_python is not None:
        r = probe(calvin_python, calvin_root)
        res["out_of_process"] = r["ok"]
        res.update({"describe": r["describe"]} if r["ok"] else {"error": f"{calvin_python}: {r['error']}"})
    res["ok"] = res["in_process"] or bool(res.get("out_of_process"))
    return res


def _fixes(report: dict[str, Any]) -> list[str]:
    fixes = []
    if not report["render"]["tiny"]["ok"]:
        fixes.append(f"tiny renderer: {report['render']['tiny'].get('error')} (pip install pybullet)")
    if not report["render"]["egl"]["ok"]:
        fixes.append(
            "egl renderer: needs pybullet's eglRenderer plugin and libEGL (apt install libegl1 libgl1; "
            "on a GPU box also the NVIDIA EGL vendor file); evaluations use --renderer tiny meanwhile"
        )
    if not report["torch"]["ok"]:
        fixes.append("torch: pip install torch (CPU: --index-url https://download.pytorch.org/whl/cpu)")
    if not report["packages"].get("rerun"):
        fixes.append("rerun: pip install rerun-sdk (only for gevrm viz)")
    for metric in METRIC_WEIGHTS:
        w = report["weights"][metric]
        if not w["ok"]:
            first = w["missing"][0]
            fixes.append(
                f"{metric} weights: fetch {first['file']} from {first['url']} and pass --weights-dir DIR"
            )
    if report["calvin"].get("error"):
        fixes.append(f"calvin_env: {report['calvin']['error']}")
    elif not report["calvin"]["ok"]:
        fixes.append(
            "calvin_env: git clone --recurse-submodules https://github.com/mees/calvin_env && pip install -e calvin_env "
            "(or pass --calvin-python /path/to/calvin/venv/bin/python)"
        )
    return fixes


def doctor(
    require: Annotated[
        Optional[str],
        typer.Option("--require", help=f"Comma list that must work: {', '.join(REQUIREMENTS)}."),
    ] = None,
    weights_dir: Annotated[
        Optional[Path], typer.Option("--weights-dir", help="Folder with metric weights.")
    ] = None,
    calvin_python: Annotated[
        Optional[Path], typer.Option("--calvin-python", help="Python to test for calvin_env.")
    ] = None,
    calvin_root: Annotated[
        Optional[Path],
        typer.Option("--calvin-root", help="Build calvin_env on this split (default: its own conf)."),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Check headless rendering, packages, torch devices, metric weights and calvin_env; say how to fix gaps.

    Exits 1 when something named in --require cannot work.

    Examples:
      gevrm doctor
      gevrm doctor --require tiny,fid --weights-dir ~/weights
      gevrm doctor --require calvin --calvin-python ~/calvin/.venv/bin/python --json
    """
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.utils import to_json_text

    wanted = [r.strip().lower() for r in (require or "").split(",") if r.strip()]
    unknown = [r for r in wanted if r not in REQUIREMENTS]
    if unknown:
        raise ConfigError("--require", unknown[0], f"unknown check (known: {', '.join(REQUIREMENTS)})")
    with c_stdout_to_stderr():
        report: dict[str, Any] = {
            "packages": check_packages(),
            "render": {r: check_render(r) for r in ("tiny", "egl")},
            "torch": check_torch(),
            "weights": check_weights(weights_dir),
            "calvin": check_calvin(calvin_python, calvin_root),
        }
    status = {
        "tiny": report["render"]["tiny"]["ok"],
        "egl": report["render"]["egl"]["ok"],
        "calvin": report["calvin"]["ok"],
        "torch": report["torch"]["ok"],
        "cuda": bool(report["torch"].get("cuda")),
        "rerun": bool(report["packages"].get("rerun")),
        **{m: report["weights"][m]["ok"] for m in METRIC_WEIGHTS},
    }
    report["status"] = status
    report["fixes"] = _fixes(report)
    failed = [r for r in wanted if not status[r]]
    report["required_failed"] = failed
    if as_json:
        typer.echo(to_json_text(report))
    else:
        _render(report)
    if failed:
        err.print(f"[red]error:[/red] required but not working: {', '.join(failed)}", highlight=False)
        raise typer.Exit(1)


def _render(report: dict[str, Any]) -> None:
    from rich.table import Table

    t = Table(title="gevrm doctor", title_justify="left")
    t.add_column("check", style="bold")
    t.add_column("status")
    t.add_column("details")
    ok = {True: "[green]ok[/green]", False: "[red]missing[/red]"}
    for r, res in report["render"].items():
        detail = f"static {res['static_ms']} ms, gripper {res['gripper_ms']} ms" if "static_ms" in res else ""
        if res.get("error"):
            detail = (detail + "; " if detail else "") + res["error"]
        t.add_row(f"render {r}", ok[res["ok"]], detail)
    tr = report["torch"]
    t.add_row(
        "torch", ok[tr["ok"]], f"threads {tr.get('threads')}, devices {', '.join(tr.get('devices', []))}"
    )
    for name, v in report["packages"].items():
        t.add_row(name, ok[v is not None], v or "not installed")
    for metric in METRIC_WEIGHTS:
        w = report["weights"][metric]
        t.add_row(
            f"{metric} weights", ok[w["ok"]], ", ".join(w["found"]) or f"none of {len(w['missing'])} files"
        )
    c = report["calvin"]
    t.add_row(
        "calvin_env",
        ok[c["ok"]],
        f"env builds in process: {c['in_process']}, out of process: {c.get('out_of_process', '-')}"
        + (
            f", calvin_env {(c['describe'].get('calvin_env_git') or {}).get('commit', '?')}"
            if c.get("describe")
            else ""
        ),
    )
    out.print(t)
    for fix in report["fixes"]:
        out.print(f"[yellow]fix:[/yellow] {fix}", highlight=False)
