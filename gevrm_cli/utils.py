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


def env_local_rank() -> int:
    """torchrun's ``LOCAL_RANK`` (the process's index on its node); 0 outside torchrun."""
    from gevrm_cli.errors import ConfigError

    value = os.environ.get("LOCAL_RANK", "0")
    try:
        return int(value)
    except ValueError:
        raise ConfigError("LOCAL_RANK", value, "must be an integer (set by torchrun)") from None


def resolve_device(device: str, local_rank: int | None = None, field: str = "train.device") -> torch.device:
    """``auto`` → the local GPU when CUDA is available, else CPU. ``cuda`` under torchrun → ``cuda:LOCAL_RANK``.

    ``local_rank`` None reads torchrun's ``LOCAL_RANK``, so every rank (and every eval worker it
    spawns) lands on its own GPU, ``LOCAL_RANK mod`` the visible count. Training, the policy factory
    and evaluation share it, so it sits below all three.
    """
    import torch

    from gevrm_cli.errors import ConfigError

    rank = env_local_rank() if local_rank is None else local_rank
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(field, device, "CUDA is not available on this machine (use cpu or auto)")
        if device == "cuda":
            # modulo: one visible GPU per process (SLURM) gives cuda:0, and eval ranks may outnumber GPUs
            device = f"cuda:{rank % max(torch.cuda.device_count(), 1)}"
    try:
        return torch.device(device)
    except RuntimeError:
        raise ConfigError(field, device, "not a torch device (cpu, cuda, cuda:1, auto)") from None


def inference_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of sampling for ``precision`` (auto | fp32 | bf16): auto is bf16 on CUDA (the
    paper's Table 6 and Open-Sora sample in bf16) and fp32 elsewhere; None means no autocast."""
    import torch

    from gevrm_cli.errors import ConfigError

    if precision not in ("auto", "fp32", "bf16"):
        raise ConfigError("precision", precision, "must be auto, fp32 or bf16")
    if precision == "bf16" or (precision == "auto" and device.type == "cuda"):
        return torch.bfloat16
    return None


def inference_autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """Autocast to ``dtype`` on ``device`` for a sampling call; a no-op for None (fp32)."""
    import torch

    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def enable_tf32(device: torch.device) -> None:
    """TF32 matmuls and convolutions on CUDA (Ampere+; fp32 keeps its range, 10 mantissa bits): what
    Open-Sora's scripts turn on. Nothing changes for a CPU device."""
    import torch

    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run a chain's batch-1 policy forwards on one intra-op thread, whatever runs it.

    Why: two eval workers with torch's default two threads each on a 2-core machine made a small
    encoder forward several times slower (bench/README.md §2.12), and the thread count changes the
    order of float reductions, so results could differ between --workers 0, 1, 2. One thread
    everywhere is both the fast setting for batch-1 inference and the one that keeps results
    independent of --workers.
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
