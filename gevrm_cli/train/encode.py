"""`gevrm encode`: VAE-encode every training clip once, so the planner's DiT trains without the VAE.

On CPU the VAE encode is most of a planner step (bench/bench_planner.py: ~10x more samples/s on
latents). Deliberate deviation from Open-Sora, which samples the VAE posterior afresh every step:
a latents file holds ONE draw per clip (or the posterior mean with ``sample=False``).

File (format ``gevrm-latents``, version 1)::

    attrs: format, format_version, fps, source, vae (path + sha256), clips (JSON of ClipsConfig), created_by
    latents (N, C, T_lat, h, w) float32     text, task (N,) str     episode, start (N,) int64

    gevrm encode --vae runs/vae --data mini.h5 --out mini_latents.h5 --set clips.frames=17 --set clips.size=64
    gevrm train planner --recipe recipes/minicalvin/planner.yaml --data mini_latents.h5 --vae runs/vae

``--vae`` also takes the released hpcai-tech/OpenSora-VAE-v1.2 folder (or its ``model.safetensors``),
loaded strictly into ``vae_model`` (default: OpenSoraVAE_V1_2). Under ``torchrun --nproc-per-node N``
rank r encodes the r-th contiguous slice of the clips into a part file beside ``out`` (a filesystem
every rank sees) and rank 0 merges the parts into ``out`` atomically; rank r draws its posterior
samples from ``seed + r``, so only ``sample=False`` gives the one-process file exactly.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections import OrderedDict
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
from gevrm_cli.models.vae2d import DiagonalGaussian
from gevrm_cli.models.vae3d import VideoAutoencoder, VideoVAEConfig, check_frame_count
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.vae import load_vae
from gevrm_cli.utils import atomic_path, sha256_file

LATENTS_FORMAT = "gevrm-latents"
LATENTS_VERSION = 1
OPENSORA_VAE = "opensora-v1.2"
"""``vae_kind`` attribute of latents made with the released Open-Sora VAE (else ``gevrm``)."""


@dataclasses.dataclass
class EncodeConfig:
    """`gevrm encode` settings."""

    vae: str = ""
    """VAE checkpoint (`gevrm train vae`), or the released OpenSora-VAE-v1.2 folder / model.safetensors."""
    vae_model: VideoVAEConfig = dataclasses.field(default_factory=VideoVAEConfig.opensora_v1_2)
    """Architecture of a released VAE given as ``vae`` (a gevrm checkpoint carries its own)."""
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


def released_vae_file(path: str | Path) -> Path | None:
    """``model.safetensors`` of a released Open-Sora VAE (a .safetensors file, or a folder without a
    gevrm checkpoint's config); None for a gevrm checkpoint or run folder."""
    path = Path(path)
    if path.is_file() and path.suffix == ".safetensors":
        return path
    conf = path / ckpt.CONFIG_FILE
    if (path / ckpt.MODEL_FILE).is_file() and conf.is_file():
        try:
            stored = json.loads(conf.read_text())
        except json.JSONDecodeError:
            return None
        if "kind" not in stored and "model" not in stored:  # the hub's config.json, not ours
            return path / ckpt.MODEL_FILE
    return None


def open_vae(cfg: EncodeConfig, device: torch.device) -> tuple[VideoAutoencoder, Path, str]:
    """(VAE in eval mode, its weights file, vae_kind) from a gevrm checkpoint or a released folder."""
    from gevrm_cli.models.checkpoints_opensora import load_opensora_vae

    released = released_vae_file(cfg.vae)
    if released is None:
        return load_vae(cfg.vae, device), ckpt.resolve_checkpoint(cfg.vae) / ckpt.MODEL_FILE, "gevrm"
    vae = VideoAutoencoder(cfg.vae_model)
    load_opensora_vae(vae, released)  # strict: every published key, equal shapes
    return vae.to(device).eval(), released, OPENSORA_VAE


class FramePosteriors:
    """The spatial VAE's posterior of each dataset row, computed once and kept (least recently used
    first out, up to ``max_bytes``): overlapping clips share most frames (17 frames 4 rows apart at
    stride 2 put each row in about 8 clips), and the 2D encoder is over 90 % of a clip's encode on CPU.
    Draws are taken per clip from the cached moments in the order :meth:`VideoAutoencoder.encode`
    takes them, so the latents are the ones encoding each clip's pixels would give."""

    def __init__(self, vae: VideoAutoencoder, clips: VideoClips, device: torch.device,
                 max_bytes: int = 2**30) -> None:  # fmt: skip
        self.vae, self.clips, self.device, self.max_bytes = vae, clips, device, max_bytes
        self._cache: OrderedDict[int, torch.Tensor] = OrderedDict()  # row -> (2, 4, h, w) mean, logvar
        self._bytes = 0

    def _fill(self, rows: np.ndarray) -> None:
        missing = np.unique(rows[[int(r) not in self._cache for r in rows]])  # sorted, as read_rows needs
        if len(missing):
            post = self.vae.spatial_vae.posterior(self.clips.read_rows(missing).to(self.device))
            for r, m, lv in zip(missing, post.mean, post.logvar, strict=True):
                self._cache[int(r)] = torch.stack([m, lv])
                self._bytes += self._cache[int(r)].nbytes
        keep = np.unique(rows)
        for r in keep:
            self._cache.move_to_end(int(r))
        while self._bytes > self.max_bytes and len(self._cache) > len(keep):  # the batch's own rows stay
            self._bytes -= self._cache.popitem(last=False)[1].nbytes

    def encode(self, clip_rows: list[np.ndarray], generator: torch.Generator | None = None,
               sample: bool = True) -> torch.Tensor:  # fmt: skip
        """Normalised latents (B, C, T_lat, h, w) of the clips whose frames are ``clip_rows``."""
        rows = np.concatenate(clip_rows)
        self._fill(rows)
        moments = torch.stack([self._cache[int(r)] for r in rows])  # (B·T, 2, 4, h, w), clip-major
        post = DiagonalGaussian(moments[:, 0], moments[:, 1])
        x_z = self.vae.spatial_vae.scaled_latents(post, generator, sample)
        b, t = len(clip_rows), len(clip_rows[0])
        x_z = x_z.view(b, t, *x_z.shape[1:]).permute(0, 2, 1, 3, 4)  # (B, 4, T, h, w)
        return self.vae.encode_spatial_latents(x_z, generator=generator, sample=sample)


def _part_path(out: Path, rank: int, world: int) -> Path:
    return out.with_name(f".{out.name}.part{rank}-of-{world}.h5")


def encode_latents(cfg: EncodeConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Encode every clip of ``cfg.data`` (this rank's slice under torchrun); returns a summary dict."""
    from gevrm_cli.train.distributed import barrier, setup_distributed

    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise DatasetFormatError(out, "output exists (use --overwrite to replace it)")
    info = setup_distributed(cfg.device)
    device = info.device
    vae, weights, vae_kind = open_vae(cfg, device)
    check_frame_count(cfg.clips.frames, "clips.frames", vae.cfg.micro_frame_size)
    clips = VideoClips(cfg.data, cfg.clips)
    n = len(clips)
    if n == 0:
        raise GevrmError(f"nothing to encode: {clips.selection_report()}")
    with open_dataset(cfg.data) as ds:
        fps = float(ds.fps) / cfg.clips.frame_interval
    shape = (n, *vae.latent_shape(cfg.clips.frames, cfg.clips.size, cfg.clips.size))
    lo, hi = n * info.rank // info.world_size, n * (info.rank + 1) // info.world_size
    bar = ensure(progress)
    bar.start(hi - lo, "encode")
    t0 = time.perf_counter()
    g = torch.Generator(device).manual_seed(cfg.seed + info.rank)  # one process: seed, as before
    attrs = {
        "format": LATENTS_FORMAT,
        "format_version": LATENTS_VERSION,
        "fps": fps,
        "source": str(Path(cfg.data).resolve()),
        "vae": str((weights.parent if vae_kind == "gevrm" else Path(cfg.vae)).resolve()),
        "vae_sha256": sha256_file(weights),
        "vae_kind": vae_kind,
        "clips": json.dumps(to_dict(cfg.clips)),
        "sample": bool(cfg.sample),
        "created_by": f"gevrm {__version__} encode",
    }
    if vae_kind != "gevrm":
        attrs["vae_model"] = json.dumps(to_dict(cfg.vae_model))
    part = out if not info.distributed else _part_path(out, info.rank, info.world_size)
    with atomic_path(part, suffix=".h5") as tmp, h5py.File(tmp, "w") as f:
        chunks = (1, *shape[1:]) if hi > lo else None  # a rank of more ranks than clips writes none
        lat = f.create_dataset("latents", (hi - lo, *shape[1:]), dtype=np.float32, chunks=chunks)
        if not info.distributed:
            _write_index(f, clips, attrs)
        frames = FramePosteriors(vae, clips, device)
        for b0 in range(lo, hi, cfg.batch_size):
            idx = range(b0, min(b0 + cfg.batch_size, hi))
            with torch.no_grad():
                z = frames.encode([clips.rows(i) for i in idx], generator=g, sample=cfg.sample)
            lat[b0 - lo : b0 - lo + z.shape[0]] = z.float().cpu().numpy()
            bar.advance(z.shape[0])
    if info.distributed:
        barrier(info)  # every part is on disk
        if info.is_main:
            _merge_parts(out, info.world_size, shape, clips, attrs)
    elapsed = time.perf_counter() - t0
    return {
        "out": str(out),
        "clips": n,
        "latent_shape": list(shape[1:]),
        "seconds": elapsed,
        "clips_per_s": n / elapsed,
        "world_size": info.world_size,
    }


def _write_index(f: h5py.File, clips: VideoClips, attrs: dict[str, Any]) -> None:
    strs = h5py.string_dtype("utf-8")
    f.create_dataset("text", data=np.array(clips.texts, dtype=object), dtype=strs)
    f.create_dataset("task", data=np.array(clips.tasks, dtype=object), dtype=strs)
    f.create_dataset("episode", data=clips.episodes)
    f.create_dataset("start", data=clips.starts)
    f.attrs.update(attrs)


def _merge_parts(
    out: Path, world: int, shape: tuple[int, ...], clips: VideoClips, attrs: dict[str, Any]
) -> None:
    """Rank 0: the ranks' part files, in rank order, into ``out`` (atomically); the parts removed."""
    parts = [_part_path(out, r, world) for r in range(world)]
    with atomic_path(out, suffix=".h5") as tmp, h5py.File(tmp, "w") as f:
        lat = f.create_dataset("latents", shape, dtype=np.float32, chunks=(1, *shape[1:]))
        _write_index(f, clips, attrs)
        row = 0
        for part in parts:
            with h5py.File(part, "r") as src:
                m = src["latents"].shape[0]
                for i in range(0, m, 256):  # bounded memory however large a part is
                    lat[row + i : row + min(i + 256, m)] = src["latents"][i : i + 256]
                row += m
        if row != shape[0]:
            raise GevrmError(f"{out}: the rank parts hold {row} clips, expected {shape[0]}")
    for part in parts:
        part.unlink()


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
