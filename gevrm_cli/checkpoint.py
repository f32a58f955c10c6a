"""Checkpoints: safetensors weights + config.json + a weights-only training state, written atomically.

Training writes them (``train/trainer.py``); the policy factory, the planner loader and evaluation
read them, so the format lives here, below both ``train/`` and ``evaluation/``.

Layout (the Trainer contract in the brief)::

    OUT/checkpoints/00000500/model.safetensors   weights (DDP/compile prefixes stripped)
                            ema.safetensors     EMA of the trainable tensors only (when EMA is on)
                            config.json         the stage config: architecture, normalizer stats, step
                            train_state.pt      optimizer, scheduler, RNG states, data position
    OUT/checkpoints/last -> 00000500            always the newest complete checkpoint
    OUT/checkpoints/index.json                  {step: metric} for keep_top_k

A checkpoint folder is written under a temporary name and renamed into place, then ``last`` is
switched with an atomic symlink replace, so a crash mid-save leaves the previous ``last`` intact.
``train_state.pt`` holds only tensors and plain containers and is read with ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.utils import write_json

log = logging.getLogger(__name__)

MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
CONFIG_FILE = "config.json"
STATE_FILE = "train_state.pt"
LAST = "last"
INDEX_FILE = "index.json"


def strip_prefixes(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove ``module.`` / ``_orig_mod.`` key prefixes from a state dict saved by someone else."""
    out = {}
    for k, v in state.items():
        changed = True
        while changed:
            changed = False
            for p in ("module.", "_orig_mod.", "_fsdp_wrapped_module."):
                if k.startswith(p):
                    k, changed = k[len(p) :], True
        out[k.replace("._fsdp_wrapped_module", "").replace("._orig_mod", "")] = v
    return out


def _for_safetensors(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """CPU, contiguous, no shared storage (safetensors refuses tied weights)."""
    seen: set[tuple[int, int]] = set()
    out = {}
    for k, v in state.items():
        t = v.detach().cpu().contiguous()
        key = (t.untyped_storage().data_ptr(), t.storage_offset())
        if t.numel() and key in seen:
            t = t.clone()
        seen.add(key)
        out[k] = t
    return out


def save_checkpoint(
    root: str | Path,
    step: int,
    model_state: dict[str, torch.Tensor],
    config: dict[str, Any],
    train_state: dict[str, Any] | None = None,
    ema_state: dict[str, torch.Tensor] | None = None,
    metric: float | None = None,
    keep_last: int = 2,
    keep_top_k: int = 0,
) -> Path:
    """Write ``root/{step:08d}/`` atomically, point ``root/last`` at it, prune old ones; return the folder."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):  # left by a process killed mid-save
        shutil.rmtree(stale, ignore_errors=True)
    name = f"{step:08d}"
    tmp = root / f".tmp-{name}-{os.getpid()}"
    tmp.mkdir()
    try:
        meta = {"step": str(step), "format": "gevrm-checkpoint"}
        save_file(_for_safetensors(model_state), str(tmp / MODEL_FILE), metadata=meta)
        if ema_state is not None:
            save_file(_for_safetensors(ema_state), str(tmp / EMA_FILE), metadata=meta)
        (tmp / CONFIG_FILE).write_text(json.dumps({**config, "step": step}, indent=2, default=str) + "\n")
        if train_state is not None:
            torch.save(train_state, tmp / STATE_FILE)
        final = root / name
        if final.exists():  # re-saving a step (e.g. after a resume): move the old one aside first
            old = root / f".tmp-old-{name}-{os.getpid()}"
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    _point_last(root, name)
    index = _read_index(root)
    index[str(step)] = metric
    write_json(root / INDEX_FILE, index)
    prune_checkpoints(root, keep_last=keep_last, keep_top_k=keep_top_k)
    return root / name


def _point_last(root: Path, name: str) -> None:
    link = root / LAST
    tmp_link = root / f".tmp-last-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        tmp_link.unlink()
    try:
        tmp_link.symlink_to(name, target_is_directory=True)
        if link.is_dir() and not link.is_symlink():
            shutil.rmtree(link)
        os.replace(tmp_link, link)  # atomic on POSIX
    except OSError:  # filesystems without symlinks: a real copy, swapped in via rename
        copy = root / f".tmp-lastcopy-{os.getpid()}"
        shutil.copytree(root / name, copy)
        old = root / f".tmp-lastold-{os.getpid()}"
        if link.exists() or link.is_symlink():
            os.replace(link, old)
        os.replace(copy, link)
        shutil.rmtree(old, ignore_errors=True)


def _read_index(root: Path) -> dict[str, float | None]:
    p = root / INDEX_FILE
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return {}


def list_checkpoints(root: str | Path) -> list[int]:
    """Steps of the complete checkpoints under ``root``, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.name.isdigit() and (p / MODEL_FILE).is_file())


def prune_checkpoints(root: str | Path, keep_last: int = 2, keep_top_k: int = 0) -> list[int]:
    """Delete checkpoints outside (the ``keep_last`` newest) ∪ (the ``keep_top_k`` lowest metric) ∪ last."""
    root = Path(root)
    steps = list_checkpoints(root)
    if not steps:
        return []
    keep = set(steps[-max(keep_last, 1) :])
    index = _read_index(root)
    scored = [(m, int(s)) for s, m in index.items() if m is not None and int(s) in steps]
    keep |= {s for _, s in sorted(scored)[: max(keep_top_k, 0)]}
    last = root / LAST
    if last.is_symlink():
        keep.add(int(os.readlink(last)))
    removed = [s for s in steps if s not in keep]
    for s in removed:
        shutil.rmtree(root / f"{s:08d}", ignore_errors=True)
    if removed:
        write_json(root / INDEX_FILE, {k: v for k, v in index.items() if int(k) not in removed})
    return removed


def resolve_checkpoint(path: str | Path) -> Path:
    """A run folder, its ``checkpoints/`` folder, or one checkpoint folder → the checkpoint folder."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(path, "checkpoint not found")
    for cand in (path, path / LAST, path / "checkpoints" / LAST):
        if (cand / MODEL_FILE).is_file() and (cand / CONFIG_FILE).is_file():
            return cand
    raise DatasetFormatError(
        path,
        f"not a gevrm checkpoint (expected {MODEL_FILE} + {CONFIG_FILE}, or checkpoints/last/ inside it)",
    )


def model_sha256(path: str | Path) -> str:
    """sha256 of a checkpoint's model.safetensors (identifies the weights)."""
    from gevrm_cli.utils import sha256_file

    return sha256_file(resolve_checkpoint(path) / MODEL_FILE)


def read_checkpoint_config(path: str | Path) -> dict[str, Any]:
    ckpt = resolve_checkpoint(path)
    try:
        return json.loads((ckpt / CONFIG_FILE).read_text())
    except json.JSONDecodeError as e:
        raise DatasetFormatError(ckpt / CONFIG_FILE, f"not valid JSON ({e})") from None


def load_weights(path: str | Path, ema: bool = True) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(state dict, config) of a checkpoint; with ``ema``, the EMA tensors laid over model.safetensors
    (ema.safetensors holds only what the EMA tracks: the frozen VAE and buffers are stored once)."""
    ckpt = resolve_checkpoint(path)
    files = ([ckpt / EMA_FILE] if ema and (ckpt / EMA_FILE).is_file() else []) + [ckpt / MODEL_FILE]
    state: dict[str, torch.Tensor] = {}
    for file in files:  # EMA first; then only the tensors it lacks, read lazily, so none is held twice
        try:
            with safe_open(str(file), framework="pt", device="cpu") as f:
                keys = list(f.keys())  # safe_open has keys() but no __iter__
                for name, key in strip_prefixes(dict(zip(keys, keys))).items():  # type: ignore[arg-type]
                    if name not in state:
                        state[name] = f.get_tensor(key)
        except Exception as e:  # safetensors raises its own error types for corrupt headers
            raise DatasetFormatError(file, f"cannot read safetensors ({e})") from None
    return state, read_checkpoint_config(ckpt)


def load_train_state(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The optimizer/scheduler/RNG/step state, read with ``weights_only=True`` (no arbitrary pickle)."""
    ckpt = resolve_checkpoint(path)
    file = ckpt / STATE_FILE
    if not file.is_file():
        raise DatasetFormatError(
            ckpt, f"{STATE_FILE} missing: this checkpoint holds weights only and cannot resume"
        )
    return torch.load(file, map_location=map_location, weights_only=True)
