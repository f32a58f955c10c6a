"""Small shared helpers: atomic file writes, JSON results, run metadata, seeding."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch


@contextlib.contextmanager
def atomic_path(final: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; rename it over ``final`` only if the block succeeds.

    A crash or exception never leaves a half-written ``final`` (the temporary is removed).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=suffix or ".tmp", dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
    try:
        yield tmp_path
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and (obj != obj or obj in (float("inf"), float("-inf"))):
        return None
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON atomically (numpy values and paths converted)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_to_jsonable(data), indent=2, sort_keys=False) + "\n")
    return path


def to_json_text(data: Any) -> str:
    return json.dumps(_to_jsonable(data), indent=2)


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def git_hash() -> str | None:
    """The toolkit's git commit when run from a checkout, else None."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def run_metadata() -> dict[str, Any]:
    """What makes a result reproducible: versions of the toolkit and its main dependencies."""
    # importlib.metadata reads versions without importing torch/rerun (seconds per process).
    from importlib import metadata

    from gevrm_cli import __version__

    versions: dict[str, str | None] = {}
    for dist in ("torch", "numpy", "h5py", "pybullet", "rerun-sdk", "opencv-python-headless"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "gevrm_version": __version__,
        "git": git_hash(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "command": " ".join(sys.argv),
        "packages": versions,
    }


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``auto`` → the local GPU when CUDA is available, else CPU. ``cuda`` under torchrun → ``cuda:LOCAL_RANK``.

    Training, the policy factory and evaluation share it, so it sits below all three.
    """
    import torch

    from gevrm_cli.errors import ConfigError

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(
                "train.device", device, "CUDA is not available on this machine (use cpu or auto)"
            )
        if device == "cuda":
            device = f"cuda:{local_rank}"
    try:
        return torch.device(device)
    except RuntimeError:
        raise ConfigError("train.device", device, "not a torch device (cpu, cuda, cuda:1, auto)") from None


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run a chain's batch-1 policy forwards on one intra-op thread, whatever runs it.

    Why: two eval workers with torch's default two threads each on a 2-core machine made a width-16
    encoder forward 5x slower (40 ms vs 8.6 ms measured), and the thread count changes the order of
    float reductions, so results could differ between --workers 0, 1, 2. One thread everywhere is both
    the fast setting for batch-1 inference and the one that keeps results independent of --workers.
    """
    torch = sys.modules.get("torch")
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
