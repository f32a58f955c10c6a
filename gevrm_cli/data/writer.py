"""Streaming, resumable writer for the gevrm HDF5 layout (see schema.py).

The file is written under ``<out>.partial`` and renamed at the end, so a crash never leaves a
half-written dataset at the final name. After each ``commit(state)`` the file is flushed and a
sidecar ``<out>.partial.json`` records how many rows are durable plus the caller's resume state;
``DatasetWriter(..., resume=True)`` truncates anything written after the last commit and hands
that state back, so a killed ingest continues where it stopped with an identical result.

    w = DatasetWriter("x.h5", source_format="calvin", fps=30, codec="zstd")
    w.begin_episode(source="seg0", scene="D")
    w.append({"actions": a, "robot_obs": r}, {"rgb_static": frames})
    w.end_episode()
    w.add_lang(episode=0, start=0, end=64, ann="open the drawer", task="open_drawer")
    w.commit({"next_item": 1})
    w.finalize()
"""

# size: one class, the only code that writes the format: resume, appends, index rows, commits and
# finalize share its open-file state, so they stay together.
from __future__ import annotations

import datetime as _dt
import hashlib
import itertools
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gevrm_cli import __version__
from gevrm_cli.data import schema as S
from gevrm_cli.data.appender import ChunkAppender
from gevrm_cli.data.chunks import FileMap, direct_camera
from gevrm_cli.data.codecs import check_codec, encode_frames, filter_kwargs, lowdim_codec
from gevrm_cli.data.stats import all_zero, array_stats, image_stats, sample_rows
from gevrm_cli.errors import ConfigError, DatasetFormatError

log = logging.getLogger(__name__)
_STR = h5py.string_dtype("utf-8")
# Image statistics come from a bounded, deterministic sample: evenly spaced frames, each on a
# regular pixel grid (normalisation needs a mean/std, not every pixel).
_IMG_STATS_FRAMES = 32
_IMG_STATS_PIXELS = 4096  # per sampled frame
_PENDING_FRAME_BYTES = 64 << 20  # low-dim rows held between commits (CALVIN depth is 160 KB a frame)


class DatasetWriter:
    """Append episodes (frames + cameras), language windows and metadata to one HDF5 file."""

    def __init__(
        self,
        path: str | Path,
        *,
        source_format: str,
        fps: float,
        codec: str = S.DEFAULT_CODEC,
        jpeg_quality: int = 95,
        chunk_frames: int = S.DEFAULT_CHUNK_FRAMES,
        action_space: dict[str, Any] | None = None,
        created_by: str = "",
        options: dict[str, Any] | None = None,
        resume: bool = False,
        overwrite: bool = False,
        compress_threads: int = 0,
    ) -> None:
        self.path = Path(path)
        # Threads that compress camera chunks (0: this thread). Ingest gives it --workers: the
        # cores the user lent to decoding also share the writer's compression (ChunkAppender).
        self._pool = ThreadPoolExecutor(compress_threads) if compress_threads > 0 else None
        self.codec = check_codec(codec)
        if not 1 <= int(jpeg_quality) <= 100:
            raise ConfigError("--jpeg-quality", jpeg_quality, "must be in 1..100")
        if chunk_frames < 1:
            raise ConfigError("--chunk-frames", chunk_frames, "must be >= 1")
        self.jpeg_quality = int(jpeg_quality)
        self.chunk_frames = int(chunk_frames)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.sidecar = self.path.with_name(self.path.name + ".partial.json")
        # Resume only continues an ingest made with the same options.
        self.options_hash = hashlib.sha256(
            json.dumps(
                {"codec": codec, "q": jpeg_quality, "chunk": chunk_frames, **(options or {})},
                sort_keys=True,
                default=str,
            ).encode()
        ).hexdigest()[:16]
        self.resume_state: dict[str, Any] | None = None
        self._ep_start: int | None = None
        self._ep_meta: tuple[str, str] | None = None
        # Per camera: has a nonzero pixel been written (None: unknown, e.g. JPEG bytes)?
        self._nonzero: dict[str, bool | None] = {}
        # Episode and language rows wait here until the next commit: one resize per index
        # dataset per commit instead of five per row (the writer is the serial stage;
        # bench/README.md §2.6).
        self._pending_eps: list[tuple[int, int, int, str]] = []
        self._pending_lang: list[tuple[int, int, int, str, str]] = []
        # Low-dim frame rows wait too (row, array) per key: a resize and a write per key per
        # block cost the writer dearly with short episodes (bench/README.md §2.6).
        self._pending_frames: dict[str, list[tuple[int, np.ndarray]]] = {}
        self._pending_bytes = 0
        self._appenders: dict[str, ChunkAppender | None] = {}  # per camera, see ChunkAppender
        self._extent: dict[str, int] = {}  # camera rows allocated ahead (trimmed at each commit)
        self._handles: dict[str, tuple[h5py.Dataset, tuple[int, ...]]] = {}  # see _lowdim

        if self.path.exists() and not overwrite and not resume:
            raise DatasetFormatError(self.path, "output exists (use --overwrite to replace it)")
        if not (resume and self.partial.exists() and self.sidecar.exists() and self._open_resume()):
            for p in (self.partial, self.sidecar):
                if p.exists():
                    p.unlink()
            self.f = h5py.File(
                self.partial, "w"
            )  # no libver="latest": its v3 superblock flags block reopening after a kill
            self.f.attrs["format"] = S.FORMAT
            self.f.attrs["format_version"] = S.FORMAT_VERSION
            self.f.attrs["source_format"] = source_format
            self.f.attrs["fps"] = float(fps)
            self.f.attrs["action_space"] = json.dumps(action_space or {})
            self.f.attrs["created_by"] = created_by
            self.f.attrs["gevrm_version"] = __version__
            self.f.attrs["codec"] = codec
            self.f.attrs["jpeg_quality"] = self.jpeg_quality
            for g in (S.FRAMES, S.CAMERAS, S.EPISODES, S.LANG, S.META):
                self.f.require_group(g)
            self._make_index_datasets()
            self.scene_names: list[str] = []
            self.n_frames = self.n_episodes = self.n_lang = 0

    # ------------------------------------------------------------------ setup
    def _make_index_datasets(self) -> None:
        ep, la = self.f[S.EPISODES], self.f[S.LANG]
        for name in ("start", "length"):
            ep.create_dataset(name, (0,), dtype=np.int64, maxshape=(None,), chunks=(1024,))
        ep.create_dataset("scene_id", (0,), dtype=np.uint8, maxshape=(None,), chunks=(1024,))
        ep.create_dataset("source", (0,), dtype=_STR, maxshape=(None,), chunks=(1024,))
        for name in ("episode", "start", "end"):
            la.create_dataset(name, (0,), dtype=np.int64, maxshape=(None,), chunks=(1024,))
        for name in ("ann", "task"):
            la.create_dataset(name, (0,), dtype=_STR, maxshape=(None,), chunks=(1024,))

    def _open_resume(self) -> bool:
        """Reopen an interrupted output; False (start afresh) if the partial file is unreadable."""
        side = json.loads(self.sidecar.read_text())
        if side.get("options_hash") != self.options_hash:
            raise ConfigError(
                "--resume",
                str(self.partial),
                "the interrupted ingest used different options; rerun with --overwrite",
            )
        try:
            self.f = h5py.File(self.partial, "r+")
        except OSError as e:
            # A kill during HDF5 metadata writes can leave the partial file unreadable: redo it all.
            log.warning("%s: interrupted output is unreadable (%s); starting over", self.partial, e)
            return False
        self.n_frames, self.n_episodes, self.n_lang = side["frames"], side["episodes"], side["lang"]
        self.scene_names = list(side["scene_names"])
        self._nonzero = dict(side.get("nonzero", {}))
        for name, ds in self._row_datasets():
            n = (
                self.n_episodes
                if name.startswith(S.EPISODES)
                else self.n_lang
                if name.startswith(S.LANG)
                else self.n_frames
            )
            if ds.shape[0] > n:
                ds.resize(n, axis=0)
        if side.get("open_episode"):
            start, source, scene = side["open_episode"]
            self._ep_start, self._ep_meta = int(start), (source, scene)
        self.resume_state = side.get("state")
        return True

    def _row_datasets(self) -> list[tuple[str, h5py.Dataset]]:
        out: list[tuple[str, h5py.Dataset]] = []
        for g in (S.FRAMES, S.CAMERAS, S.EPISODES, S.LANG):
            for k, ds in self.f[g].items():
                if isinstance(ds, h5py.Dataset):
                    out.append((f"{g}/{k}", ds))
        return out

    def _lowdim(self, key: str, value: np.ndarray) -> h5py.Dataset:
        # Handles are kept: h5py's group lookups and attribute reads are costly with short blocks
        # (bench/README.md §2.6); a dataset's row shape never changes, so one check suffices.
        known = self._handles.get(f"{S.FRAMES}/{key}")
        if known is not None and known[1] == value.shape[1:]:
            return known[0]
        ds = self._lowdim_dataset(key, value)
        self._handles[f"{S.FRAMES}/{key}"] = (ds, tuple(value.shape[1:]))
        return ds

    def _lowdim_dataset(self, key: str, value: np.ndarray) -> h5py.Dataset:
        g = self.f[S.FRAMES]
        if key in g:
            ds = g[key]
            if ds.shape[1:] != value.shape[1:]:
                raise DatasetFormatError(
                    self.path, f"frames/{key}: shape {value.shape[1:]} differs from earlier {ds.shape[1:]}"
                )
            return ds
        rows = max(1, min(4096, (1 << 16) // max(1, int(np.prod(value.shape[1:])) * value.dtype.itemsize)))
        return g.create_dataset(
            key,
            (0, *value.shape[1:]),
            dtype=value.dtype,
            maxshape=(None, *value.shape[1:]),
            chunks=(rows, *value.shape[1:]),
            **filter_kwargs(lowdim_codec(self.codec)),
        )

    def _camera(self, name: str, shape: tuple[int, ...]) -> h5py.Dataset:
        known = self._handles.get(f"{S.CAMERAS}/{name}")
        if known is not None and known[1] == tuple(shape):
            return known[0]
        ds = self._camera_dataset(name, shape)
        self._handles[f"{S.CAMERAS}/{name}"] = (ds, tuple(shape))
        return ds

    def _camera_dataset(self, name: str, shape: tuple[int, ...]) -> h5py.Dataset:
        g = self.f[S.CAMERAS]
        if name in g:
            ds = g[name]
            if (int(ds.attrs["height"]), int(ds.attrs["width"])) != tuple(shape[:2]):
                raise DatasetFormatError(
                    self.path, f"cameras/{name}: frame size {shape[:2]} differs from earlier"
                )
            return ds
        h, w = shape[:2]
        if self.codec in ("jpeg", "png"):
            ds = g.create_dataset(name, (0,), dtype=h5py.vlen_dtype(np.uint8), maxshape=(None,), chunks=(64,))
        else:
            ds = g.create_dataset(
                name,
                (0, *shape),
                dtype=np.uint8,
                maxshape=(None, *shape),
                chunks=(self.chunk_frames, *shape),
                **filter_kwargs(self.codec),
            )
        ds.attrs.update(
            {"codec": self.codec, "quality": self.jpeg_quality, "height": h, "width": w, "channels": shape[2]}
        )
        return ds

    # ------------------------------------------------------------------ writing
    def scene_index(self, scene: str) -> int:
        if scene not in self.scene_names:
            self.scene_names.append(scene)
        return self.scene_names.index(scene)

    def begin_episode(self, source: str = "", scene: str = "") -> int:
        if self._ep_start is not None:
            raise RuntimeError("begin_episode called twice without end_episode")
        self._ep_start, self._ep_meta = self.n_frames, (source, scene)
        return self.n_episodes

    def append(self, frames: dict[str, np.ndarray], cameras: dict[str, Any] | None = None) -> None:
        """Append T rows. ``cameras`` values: uint8 (T, H, W, 3) arrays, or lists of encoded bytes
        (from ``codecs.encode_frames``, done in worker processes) with an ``(H, W, C)`` shape given
        as ``{"bytes": [...], "shape": (H, W, C)}``."""
        if self._ep_start is None:
            raise RuntimeError("append outside begin_episode/end_episode")
        lengths = {k: len(v) for k, v in frames.items()}
        cams = cameras or {}
        for k, v in cams.items():
            lengths[f"cameras/{k}"] = len(v["bytes"]) if isinstance(v, dict) else len(v)
        if len(set(lengths.values())) > 1:
            raise DatasetFormatError(self.path, f"mismatched array lengths in one append: {lengths}")
        if not lengths:
            return
        t = next(iter(lengths.values()))
        n0 = self.n_frames
        if S.SCENE_ID not in frames:  # per-frame scene id, from the open episode's scene
            frames = {**frames, S.SCENE_ID: np.full(t, self.scene_index(self._ep_meta[1]), dtype=np.uint8)}
        for k, v in frames.items():
            v = np.asarray(v)
            self._lowdim(k, v)  # creates the dataset, checks the row shape
            self._pending_frames.setdefault(k, []).append((n0, v))
            self._pending_bytes += v.nbytes
        for name, v in cams.items():
            if isinstance(v, dict):
                enc, shape = v["bytes"], tuple(v["shape"])
            else:
                v = np.asarray(v)
                if v.dtype != np.uint8 or v.ndim != 4:
                    raise DatasetFormatError(
                        self.path, f"cameras/{name}: expected uint8 (T, H, W, C), got {v.dtype} {v.shape}"
                    )
                shape = v.shape[1:]
                enc = encode_frames(v, self.codec, self.jpeg_quality) if self.codec in ("jpeg", "png") else v
            ds = self._camera(name, shape)
            self._track_nonzero(name, enc)
            if name not in self._extent:
                self._extent[name] = ds.shape[0]
            if self._extent[name] < n0 + t:
                # Grown ahead (direct chunk writes need the extent): one resize per ~256 rows,
                # not per block; commit trims it to the rows written, so a resume sees no excess.
                self._extent[name] = n0 + max(t, 256)
                ds.resize(self._extent[name], axis=0)
            if self.codec in ("jpeg", "png"):
                for i, b in enumerate(enc):
                    ds[n0 + i] = b
                continue
            if name not in self._appenders:
                self._appenders[name] = ChunkAppender.for_dataset(ds, self._pool)
            appender = self._appenders[name]
            if appender is not None:
                appender.append(n0, enc)
            else:
                ds[n0 : n0 + t] = enc
        self.n_frames = n0 + t
        if self._pending_bytes > _PENDING_FRAME_BYTES:
            self._flush_frames()

    def _track_nonzero(self, name: str, frames: Any) -> None:
        seen = self._nonzero.get(name, False)
        if seen is None or seen is True:
            return
        if isinstance(frames, np.ndarray):
            # Only an all-zero camera so far pays for this scan: the first nonzero frame ends it.
            self._nonzero[name] = not all_zero(frames)
        else:
            self._nonzero[name] = None

    def end_episode(self) -> int:
        """Close the open episode; returns its index. Empty episodes are dropped."""
        if self._ep_start is None or self._ep_meta is None:
            raise RuntimeError("end_episode without begin_episode")
        start, (source, scene) = self._ep_start, self._ep_meta
        self._ep_start = self._ep_meta = None
        length = self.n_frames - start
        if length == 0:
            return -1
        e = self.n_episodes
        self._pending_eps.append((start, length, self.scene_index(scene), source))
        self.n_episodes = e + 1
        return e

    def add_episode(
        self, frames: dict[str, np.ndarray], cameras: dict[str, Any], source: str = "", scene: str = ""
    ) -> int:
        self.begin_episode(source, scene)
        self.append(frames, cameras)
        return self.end_episode()

    def add_lang(self, episode: int, start: int, end: int, ann: str, task: str = "") -> None:
        """A language window over rows [start, end) (global row indices, end exclusive)."""
        if not 0 <= start < end <= self.n_frames:
            raise DatasetFormatError(
                self.path, f"language window [{start}, {end}) outside the {self.n_frames} written frames"
            )
        i = self.n_lang
        self._pending_lang.append((episode, start, end, ann, task))
        self.n_lang = i + 1

    def set_meta(self, name: str, text: str) -> None:
        g = self.f[S.META]
        if name in g:
            del g[name]
        g.create_dataset(name, data=text, dtype=_STR)

    def set_attr(self, name: str, value: Any) -> None:
        self.f.attrs[name] = value if isinstance(value, (str, int, float, np.ndarray)) else json.dumps(value)

    def _flush_frames(self) -> None:
        for key, rows in self._pending_frames.items():
            if not rows:
                continue
            ds = self._handles[f"{S.FRAMES}/{key}"][0]
            end = rows[-1][0] + len(rows[-1][1])
            ds.resize(end, axis=0)
            contiguous = all(a[0] + len(a[1]) == b[0] for a, b in itertools.pairwise(rows))
            if contiguous:
                ds[rows[0][0] : end] = rows[0][1] if len(rows) == 1 else np.concatenate([v for _, v in rows])
            else:  # a key missing from some appends: its rows there stay zero, as before
                for n0, v in rows:
                    ds[n0 : n0 + len(v)] = v
            rows.clear()
        self._pending_bytes = 0

    def flush_rows(self) -> None:
        """Write the pending frame, episode and language rows (commit and finalize do this; call
        it before reading ``frames/``, ``episodes/`` or ``lang/`` back from an open writer)."""
        self._flush_frames()
        for group, rows, names in (
            (S.EPISODES, self._pending_eps, ("start", "length", "scene_id", "source")),
            (S.LANG, self._pending_lang, ("episode", "start", "end", "ann", "task")),
        ):
            if not rows:
                continue
            g = self.f[group]
            for name, column in zip(names, zip(*rows)):
                ds = g[name]
                n = ds.shape[0]
                ds.resize(n + len(rows), axis=0)
                ds[n:] = column if ds.dtype.kind != "O" else np.array(column, dtype=object)
            rows.clear()

    def wait_chunks(self) -> None:
        """Wait for the camera chunks being compressed and write them (the rows they came from
        may be reused afterwards)."""
        for appender in self._appenders.values():
            if appender is not None:
                appender.wait()

    def _write_pending(self) -> None:
        """Everything appended so far into the file: rows, and the cameras' chunks in flight."""
        self.flush_rows()
        for name, extent in self._extent.items():  # to the rows written: trims what append allocated ahead
            if extent != self.n_frames:
                self._handles[f"{S.CAMERAS}/{name}"][0].resize(self.n_frames, axis=0)
                self._extent[name] = self.n_frames
        for appender in self._appenders.values():
            if appender is not None:
                appender.flush()

    def commit(self, state: dict[str, Any] | None = None) -> None:
        """Make everything written so far durable, with the caller's resume state (an open
        episode is recorded too, so long CALVIN segments resume mid-way)."""
        self._write_pending()
        self.f.flush()
        side = {
            "options_hash": self.options_hash,
            "frames": self.n_frames,
            "episodes": self.n_episodes,
            "lang": self.n_lang,
            "scene_names": self.scene_names,
            "open_episode": None if self._ep_start is None else [self._ep_start, *self._ep_meta],
            "nonzero": self._nonzero,
            "state": state,
        }
        tmp = self.sidecar.with_name(self.sidecar.name + ".tmp")
        tmp.write_text(json.dumps(side))
        os.replace(tmp, self.sidecar)

    # ------------------------------------------------------------------ finishing
    def finalize(
        self, lang_embeddings: dict[str, np.ndarray] | None = None, extra_stats: dict[str, Any] | None = None
    ) -> Path:
        """Compute statistics, write the final attributes and rename to the final path."""
        if self._ep_start is not None:
            raise RuntimeError("finalize inside an open episode")
        if self.n_frames == 0:
            self.close()
            self.partial.unlink(missing_ok=True)
            self.sidecar.unlink(missing_ok=True)
            raise DatasetFormatError(self.path, "no frames were written (empty input?)")
        self._write_pending()
        stats: dict[str, Any] = {}
        for key, ds in self.f[S.FRAMES].items():
            if key in S.INDEX_KEYS:
                continue
            stats[key] = array_stats(ds[...], quantiles=True)
        self.f.flush()  # the camera statistics read the file's bytes directly
        fmap = FileMap(self.partial)
        try:
            for name, ds in self.f[S.CAMERAS].items():
                stats[f"cameras/{name}"] = self._camera_stats(name, ds, fmap)
        finally:
            fmap.close()
        stats.update(extra_stats or {})
        for name, emb in (lang_embeddings or {}).items():
            emb = np.asarray(emb, dtype=np.float32)
            if len(emb) != self.n_lang:
                raise DatasetFormatError(
                    self.path, f"lang/emb/{name}: {len(emb)} rows for {self.n_lang} windows"
                )
            self.f[S.LANG].require_group("emb").create_dataset(name, data=emb)
        self.f.attrs["stats"] = json.dumps(stats)
        self.f.attrs["scene_names"] = json.dumps(self.scene_names)
        self.f.attrs["created_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        self.f.attrs["n_frames"] = self.n_frames
        self.f.attrs["n_episodes"] = self.n_episodes
        self.close()
        os.replace(self.partial, self.path)
        self.sidecar.unlink(missing_ok=True)
        return self.path

    def _camera_stats(self, name: str, ds: h5py.Dataset, fmap: FileMap) -> dict[str, Any]:
        """Per-channel mean/std from a bounded sample; cameras known to be all zero (Bridge RLDS
        dummies) are not read at all and say so."""
        c = int(ds.attrs.get("channels", 3))
        if self._nonzero.get(name, None) is False:
            return {"count": self.n_frames, "all_zero": True, "mean": [0.0] * c, "std": [0.0] * c}
        idx = sample_rows(self.n_frames, _IMG_STATS_FRAMES)
        h, w = int(ds.attrs["height"]), int(ds.attrs["width"])
        step = max(1, int(np.ceil(np.sqrt(h * w / _IMG_STATS_PIXELS))))
        if ds.dtype == np.uint8:
            # Whole-chunk decodes from the file's bytes (finalize flushed them): h5py's strided
            # single-frame reads are slow (bench/README.md §2.6).
            direct = direct_camera(ds, fmap)
            frames = None
            try:
                if direct is not None:
                    frames = np.stack([direct.read_hwc(int(i), 1)[0, ::step, ::step] for i in idx])
            except (OSError, ValueError) as e:  # a file system that cannot memory-map: h5py reads
                log.info("%s: direct reads for statistics failed (%s); using h5py", self.partial, e)
            if frames is None:
                frames = np.stack([ds[int(i), ::step, ::step] for i in idx])
        else:
            from gevrm_cli.data.codecs import decode_image

            frames = np.stack([decode_image(ds[int(i)])[::step, ::step] for i in idx])
        out = image_stats(frames, pixel_step=1)
        out["pixel_step"] = step
        return out

    def close(self) -> None:
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)  # nothing may touch a closed file
        if getattr(self, "f", None) is not None and self.f.id.valid:
            self.f.close()

    def abort(self) -> None:
        """Close without finalising; the .partial and its sidecar stay for --resume."""
        self.close()
