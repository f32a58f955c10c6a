"""`gevrm encode`: VAE-encode every training clip once, so the planner's DiT trains without the VAE.

On CPU the VAE encode is most of a planner step (bench/bench_planner.py: ~10x more samples/s on
latents). Deliberate deviation from Open-Sora, which samples the VAE posterior afresh every step:
a latents file holds ONE draw per clip (or the posterior mean with ``sample=False``).

File (format ``gevrm-latents``, version 1)::

    attrs: format, format_version, fps, source, vae (path + sha256), clips (JSON of ClipsConfig), created_by
    latents (N, C, T_lat, h, w) float32     text, task (N,) str     episode, start (N,) int64

    gevrm encode --vae runs/vae --data mini.h5 --out mini_latents.h5 --set clips.frames=17 --set clips.size=64
    gevrm train planner --recipe recipes/minicalvin/planner.yaml --data mini_latents.h5 --vae runs/vae
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset

from gevrm_cli import __version__
from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.data.reader import open_dataset
from gevrm_cli.errors import DatasetFormatError, GevrmError
from gevrm_cli.models.vae3d import check_frame_count
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.vae import collate_clips, load_vae
from gevrm_cli.utils import atomic_path, resolve_device, sha256_file

LATENTS_FORMAT = "gevrm-latents"
LATENTS_VERSION = 1


@dataclasses.dataclass
class EncodeConfig:
    """`gevrm encode` settings."""

    vae: str = ""
    """VAE checkpoint (`gevrm train vae`)."""
    data: str = ""
    """Source gevrm HDF5 dataset."""
    out: str = "latents.h5"
    """Latents file to write."""
    clips: ClipsConfig = dataclasses.field(default_factory=ClipsConfig)
    """Clips to encode (use the planner recipe's `clips:` values)."""
    sample: bool = True
    """Store one posterior sample per clip (True, closer to Open-Sora) or the posterior mean."""
    batch_size: int = 4
    """Clips per VAE call."""
    seed: int = 0
    """Seed of the posterior samples."""
    device: str = "auto"
    """cpu, cuda, auto."""
    overwrite: bool = False
    """Replace an existing output."""


def is_latents_file(path: str | Path) -> bool:
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
    except OSError:
        return False
    return (fmt.decode() if isinstance(fmt, bytes) else fmt) == LATENTS_FORMAT


def encode_latents(cfg: EncodeConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Encode every clip of ``cfg.data``; returns a summary dict."""
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise DatasetFormatError(out, "output exists (use --overwrite to replace it)")
    device = resolve_device(cfg.device)
    vae = load_vae(cfg.vae, device)
    check_frame_count(cfg.clips.frames, "clips.frames", vae.cfg.micro_frame_size)
    clips = VideoClips(cfg.data, cfg.clips)
    n = len(clips)
    if n == 0:
        raise GevrmError(f"nothing to encode: {clips.selection_report()}")
    with open_dataset(cfg.data) as ds:
        fps = float(ds.fps) / cfg.clips.frame_interval
    vdir = ckpt.resolve_checkpoint(cfg.vae)
    shape = (n, *vae.latent_shape(cfg.clips.frames, cfg.clips.size, cfg.clips.size))
    bar = ensure(progress)
    bar.start(n, "encode")
    t0 = time.perf_counter()
    g = torch.Generator(device).manual_seed(cfg.seed)
    with atomic_path(out, suffix=".h5") as tmp, h5py.File(tmp, "w") as f:
        lat = f.create_dataset("latents", shape, dtype=np.float32, chunks=(1, *shape[1:]))
        strs = h5py.string_dtype("utf-8")
        f.create_dataset("text", data=np.array(clips.texts, dtype=object), dtype=strs)
        f.create_dataset("task", data=np.array(clips.tasks, dtype=object), dtype=strs)
        f.create_dataset("episode", data=clips.episodes)
        f.create_dataset("start", data=clips.starts)
        f.attrs.update(
            {
                "format": LATENTS_FORMAT,
                "format_version": LATENTS_VERSION,
                "fps": fps,
                "source": str(Path(cfg.data).resolve()),
                "vae": str(vdir.resolve()),
                "vae_sha256": sha256_file(vdir / ckpt.MODEL_FILE),
                "clips": json.dumps(to_dict(cfg.clips)),
                "sample": bool(cfg.sample),
                "created_by": f"gevrm {__version__} encode",
            }
        )
        for b0 in range(0, n, cfg.batch_size):
            batch = collate_clips([clips[i] for i in range(b0, min(b0 + cfg.batch_size, n))])
            with torch.no_grad():
                z = vae.encode(batch["video"].to(device), generator=g, sample=cfg.sample)
            lat[b0 : b0 + z.shape[0]] = z.float().cpu().numpy()
            bar.advance(z.shape[0])
    elapsed = time.perf_counter() - t0
    return {
        "out": str(out),
        "clips": n,
        "latent_shape": list(shape[1:]),
        "seconds": elapsed,
        "clips_per_s": n / elapsed,
    }


class LatentClips(Dataset):
    """Items of a latents file: dict(latents (C, T, h, w), text, task, episode, start)."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._file: h5py.File | None = None
        self._pid = -1
        try:
            with h5py.File(path, "r") as f:
                if int(f.attrs.get("format_version", -1)) != LATENTS_VERSION:
                    raise DatasetFormatError(
                        path, f"latents format version {f.attrs.get('format_version')} unsupported"
                    )
                self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
                self.texts = [s.decode() if isinstance(s, bytes) else str(s) for s in f["text"][...]]
                self.tasks = [s.decode() if isinstance(s, bytes) else str(s) for s in f["task"][...]]
                self.episodes = f["episode"][...].astype(np.int64)
                self.starts = f["start"][...].astype(np.int64)
        except (OSError, KeyError) as e:
            raise DatasetFormatError(path, f"not a readable gevrm latents file ({e})") from None
        self.clips = from_dict(ClipsConfig, json.loads(self.attrs["clips"]), prefix="clips.")

    def selection_report(self) -> str:
        return f"{self.path}: latents file holds 0 clips"

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        return {
            "latents": torch.from_numpy(self._file["latents"][i]),
            "text": self.texts[i],
            "task": self.tasks[i],
            "episode": int(self.episodes[i]),
            "start": int(self.starts[i]),
        }

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_file"], d["_pid"] = None, -1
        return d


def collate_latents(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "latents": torch.stack([it["latents"] for it in items]),  # (B, C, T, h, w)
        "text": [it["text"] for it in items],
        "task": [it["task"] for it in items],
        "episode": torch.tensor([it["episode"] for it in items]),
        "start": torch.tensor([it["start"] for it in items]),
    }
