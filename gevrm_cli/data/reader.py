"""Read a gevrm HDF5 dataset: format checks, index arrays, and codec-independent frame decoding.

ds = open_dataset("calvin_d.h5")
frames = ds.read_frames("rgb_static", 100, 116)   # uint8 (16, 200, 200, 3), whatever the codec
acts = ds.read("rel_actions", 100, 116)          # (16, 7)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gevrm_cli.data import codecs as _codecs  # noqa: F401  (registers hdf5plugin filters)
from gevrm_cli.data import schema as S
from gevrm_cli.data.chunks import DirectCamera, FileMap, direct_camera
from gevrm_cli.data.codecs import decode_image, split_channels
from gevrm_cli.errors import DatasetFormatError

# Slots in a per-camera chunk cache: a prime well above the chunks it holds (HDF5 hashes a chunk by
# its linear index modulo this, so consecutive chunks of one window never collide).
_CACHE_SLOTS = 1009


@dataclass(frozen=True)
class LangTable:
    """Language windows: rows [start, end) of episode ``episode``; ``ann`` instruction, ``task`` name."""

    episode: np.ndarray
    start: np.ndarray
    end: np.ndarray
    ann: list[str]
    task: list[str]

    def __len__(self) -> int:
        return len(self.start)


def _strs(ds: h5py.Dataset) -> list[str]:
    return [s.decode() if isinstance(s, bytes) else str(s) for s in ds[...]]


def window_cache_bytes(ds: h5py.Dataset, window_rows: int) -> int:
    """Bytes of chunk cache that hold every chunk a ``window_rows`` read touches, plus one (the goal
    frame after a window usually lies in the window's last chunk or the next one). Random windows
    rarely revisit older chunks, so a bigger cache only costs memory per DataLoader worker."""
    if ds.chunks is None or ds.dtype != np.uint8:  # contiguous, or per-frame JPEG/PNG heap refs
        return 0
    rows = int(ds.chunks[0])
    per_chunk = int(np.prod(ds.chunks)) * ds.dtype.itemsize
    n = -(-max(1, window_rows) // rows) + 2
    return n * per_chunk


def set_blosc_threads(n: int) -> None:
    """Blosc threads per chunk decompression in this process. c-blosc (inside hdf5plugin's filter)
    reads BLOSC_NTHREADS on every call, so this takes effect at once; it only helps on idle cores
    (bench/bench_loader.py measures it), so DataLoader workers keep 1."""
    os.environ["BLOSC_NTHREADS"] = str(max(1, int(n)))


def check_format(f: h5py.File, path: str | Path) -> int:
    fmt = f.attrs.get("format")
    if fmt is None:
        raise DatasetFormatError(
            path, "not a gevrm dataset (no 'format' attribute); convert it with `gevrm ingest`"
        )
    fmt = fmt.decode() if isinstance(fmt, bytes) else str(fmt)
    if fmt != S.FORMAT:
        raise DatasetFormatError(path, f"format is {fmt!r}, expected {S.FORMAT!r}")
    version = int(f.attrs.get("format_version", -1))
    if version not in S.SUPPORTED_VERSIONS:
        raise DatasetFormatError(
            path,
            f"format version {version} is not supported by this gevrm (supports {list(S.SUPPORTED_VERSIONS)}); "
            "upgrade gevrm or re-ingest the source",
        )
    return version


class GevrmFile:
    """A read-only handle. Open lazily per DataLoader worker (h5py handles must not cross processes)."""

    def __init__(
        self, path: str | Path, rdcc_nbytes: int = 64 * 2**20, decode_threads: int | None = None
    ) -> None:
        self.path = Path(path)
        # Blosc threads per chunk for direct reads (None: $BLOSC_NTHREADS, as the HDF5 filter does).
        self.decode_threads = decode_threads
        if not self.path.exists():
            raise DatasetFormatError(self.path, "file not found")
        partial = self.path.with_name(self.path.name + ".partial")
        try:
            self.f = h5py.File(self.path, "r", rdcc_nbytes=rdcc_nbytes)
        except OSError as e:
            hint = (
                f" (an interrupted ingest left {partial.name}; rerun it with --resume)"
                if partial.exists()
                else ""
            )
            raise DatasetFormatError(
                self.path, f"not a readable HDF5 file{hint}: {str(e).splitlines()[0]}"
            ) from None
        self._slabs: dict[tuple[int, int], _Hyperslab] = {}
        self._map = FileMap(self.path)
        self._direct: dict[str, DirectCamera | None] = {}
        try:
            self.version = check_format(self.f, self.path)
        except DatasetFormatError:
            self.f.close()
            raise

    # -------------------------------------------------------------- metadata
    @cached_property
    def attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.f.attrs.items():
            v = v.decode() if isinstance(v, bytes) else v
            if isinstance(v, str) and k in ("action_space", "stats", "scene_names"):
                v = json.loads(v)
            out[k] = v.item() if isinstance(v, np.generic) else v
        return out

    @property
    def fps(self) -> float:
        return float(self.attrs.get("fps", 0.0))

    @property
    def stats(self) -> dict[str, Any]:
        return self.attrs.get("stats", {})

    @property
    def scene_names(self) -> list[str]:
        return list(self.attrs.get("scene_names", []))

    @cached_property
    def n_frames(self) -> int:
        g = self.f[S.FRAMES]
        for k in g:
            return int(g[k].shape[0])
        for k in self.f[S.CAMERAS]:
            return int(self.f[S.CAMERAS][k].shape[0])
        return 0

    @cached_property
    def episode_starts(self) -> np.ndarray:
        return self.f[S.EPISODES]["start"][...]

    @cached_property
    def episode_lengths(self) -> np.ndarray:
        return self.f[S.EPISODES]["length"][...]

    @property
    def n_episodes(self) -> int:
        return len(self.episode_starts)

    @cached_property
    def episode_scene(self) -> list[str]:
        ids = self.f[S.EPISODES]["scene_id"][...]
        names = self.scene_names
        return [names[i] if i < len(names) else "" for i in ids]

    @cached_property
    def episode_source(self) -> list[str]:
        return _strs(self.f[S.EPISODES]["source"])

    @cached_property
    def cameras(self) -> list[str]:
        return list(self.f[S.CAMERAS].keys())

    @cached_property
    def keys(self) -> list[str]:
        return list(self.f[S.FRAMES].keys())

    def camera_info(self, name: str) -> dict[str, Any]:
        ds = self._cam(name)
        return {
            "codec": str(ds.attrs.get("codec", "none")),
            "quality": int(ds.attrs.get("quality", 0)),
            "height": int(ds.attrs["height"]),
            "width": int(ds.attrs["width"]),
        }

    @cached_property
    def lang(self) -> LangTable:
        g = self.f[S.LANG]
        return LangTable(g["episode"][...], g["start"][...], g["end"][...], _strs(g["ann"]), _strs(g["task"]))

    def lang_embeddings(self, name: str | None = None) -> np.ndarray | None:
        g = self.f[S.LANG].get("emb")
        if g is None or len(g) == 0:
            return None
        return g[name or next(iter(g.keys()))][...]

    def meta(self, name: str) -> str | None:
        g = self.f.get(S.META)
        if g is None or name not in g:
            return None
        v = g[name][()]
        return v.decode() if isinstance(v, bytes) else str(v)

    # -------------------------------------------------------------- data
    def _cam(self, name: str) -> h5py.Dataset:
        try:
            return self.f[S.CAMERAS][name]
        except KeyError:
            raise DatasetFormatError(
                self.path, f"no camera {name!r} (has: {', '.join(self.cameras) or 'none'})"
            ) from None

    def open_camera(self, name: str, window_rows: int = 1) -> h5py.Dataset:
        """The camera's dataset with its own chunk cache sized for reads of ``window_rows`` rows
        (:func:`window_cache_bytes`) instead of the file-wide default. HDF5 keeps the cache of the
        first open handle, so call this before anything else opens the camera in this file."""
        nbytes = window_cache_bytes(self._cam(name), window_rows)  # that handle is dropped here
        if nbytes == 0:
            return self._cam(name)
        dapl = h5py.h5p.create(h5py.h5p.DATASET_ACCESS)
        # w0 = 1: chunks read in full are evicted first; a window never needs them again.
        dapl.set_chunk_cache(_CACHE_SLOTS, nbytes, 1.0)
        return h5py.Dataset(h5py.h5d.open(self.f[S.CAMERAS].id, name.encode(), dapl=dapl))

    def read_frames(self, camera: str, start: int, stop: int, step: int = 1) -> np.ndarray:
        """uint8 (T, H, W, 3) for rows start:stop:step, decoded the same way for every codec."""
        ds = self._cam(camera)
        if ds.dtype == np.uint8:
            start, stop, step = slice(start, stop, step).indices(ds.shape[0])  # numpy slice rules
            direct = self.direct(ds) if step > 0 else None
            if direct is not None:
                return direct.read_hwc(start, len(range(start, stop, step)), step)
            out = np.empty((len(range(start, stop, step)), *ds.shape[1:]), np.uint8)
            if len(out):
                ds.read_direct(out, np.s_[start:stop:step])  # one hyperslab read, no temporaries
            return out
        return np.stack([decode_image(b) for b in ds[start:stop:step]])

    def read_frame_rows(self, camera: str, rows: np.ndarray) -> np.ndarray:
        """uint8 (len(rows), H, W, 3) at arbitrary sorted-or-not row indices."""
        ds = self._cam(camera)
        rows = np.asarray(rows)
        if ds.dtype == np.uint8:
            order = np.argsort(rows)
            srt = rows[order]
            if len(srt) and (np.diff(srt) >= 0).all() and srt[-1] - srt[0] + 1 <= 4 * len(srt):
                block = ds[srt[0] : srt[-1] + 1]
                out = block[srt - srt[0]]
            else:
                out = np.stack([ds[i] for i in srt])
            res = np.empty_like(out)
            res[order] = out
            return res
        return np.stack([decode_image(ds[int(i)]) for i in rows])

    def read_chw(
        self, ds: h5py.Dataset, start: int, stop: int, step: int = 1, size: tuple[int, int] | None = None
    ) -> np.ndarray:
        """uint8 (T, C, h, w) for rows start:stop:step of a camera dataset (from :meth:`open_camera`),
        resized to ``size``: one hyperslab read into a reused buffer, then one channel split into a
        fresh output in the layout torch wants (see :func:`codecs.split_channels`)."""
        if ds.dtype != np.uint8:  # per-frame JPEG/PNG bytes: one read, then decode each frame
            frames = [decode_image(b) for b in ds[start:stop:step]]
            return split_channels(np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8), size)
        count = len(range(start, stop, step))
        direct = self.direct(ds)
        if direct is not None:
            if size is None or tuple(size) == direct.frame[:2]:
                return direct.read_chw(start, count, step)
            return split_channels(direct.read_hwc(start, count, step), size)
        return split_channels(self._slab(ds, count).read(start, step), size)

    def direct(self, ds: h5py.Dataset) -> DirectCamera | None:
        """The direct (no-HDF5) reader of a uint8 camera dataset, or None where h5py must decode
        (see :mod:`gevrm_cli.data.chunks`); found once per dataset and kept."""
        name = ds.name
        if name not in self._direct:
            threads = self.decode_threads or int(os.environ.get("BLOSC_NTHREADS", "1") or 1)
            try:
                self._map.array  # noqa: B018  (maps the file; some file systems cannot)
            except (OSError, ValueError):
                self._direct[name] = None
            else:
                self._direct[name] = direct_camera(ds, self._map, threads)
        return self._direct[name]

    def _slab(self, ds: h5py.Dataset, rows: int) -> _Hyperslab:
        key = (ds.id.id, rows)
        slab = self._slabs.get(key)
        if slab is None:
            slab = self._slabs[key] = _Hyperslab(ds, rows)
        return slab

    def read(self, key: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        g = self.f[S.FRAMES]
        if key not in g:
            raise DatasetFormatError(self.path, f"no per-frame key {key!r} (has: {', '.join(self.keys)})")
        return g[key][start:stop]

    def episode_of_row(self, row: int) -> int:
        return int(np.searchsorted(self.episode_starts, row, side="right") - 1)

    def close(self) -> None:
        self._direct.clear()
        self._map.close()
        if self.f.id.valid:
            self.f.close()

    def __enter__(self) -> GevrmFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Hyperslab:
    """Reads of ``rows`` rows of one uint8 camera dataset into one reused buffer, through the
    low-level API: h5py's ``read_direct`` spends ~0.3 ms per call in Python building selections."""

    def __init__(self, ds: h5py.Dataset, rows: int) -> None:
        self.dsid, self.rows = ds.id, rows
        self.frame = tuple(ds.shape[1:])
        self.n = int(ds.shape[0])
        self.fspace = ds.id.get_space()
        self.buf = np.empty((rows, *self.frame), np.uint8)
        self.mspace = h5py.h5s.create_simple(self.buf.shape)

    def read(self, start: int, step: int = 1) -> np.ndarray:
        if self.rows == 0:
            return self.buf
        last = start + (self.rows - 1) * step
        if start < 0 or last >= self.n:
            raise IndexError(f"rows {start}..{last} outside 0..{self.n - 1}")
        zeros = (0,) * len(self.frame)
        self.fspace.select_hyperslab(
            (start, *zeros),
            (self.rows, *(1,) * len(self.frame)),
            (step, *(1,) * len(self.frame)),
            (1, *self.frame),
        )
        self.dsid.read(self.mspace, self.fspace, self.buf)
        return self.buf


def open_dataset(path: str | Path) -> GevrmFile:
    return GevrmFile(path)
