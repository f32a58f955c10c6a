"""``WindowDataset``: the torch Dataset every training stage reads from a gevrm HDF5 file.

A sample is a window of ``window`` frames at ``stride`` inside one episode (never across an
episode boundary), its per-frame arrays, the language window it lies in, and optionally a future
frame as the goal (goal relabelling, docs/bridge_policy.md §1.4).

    ds = WindowDataset("calvin_d.h5", window=16, cameras=("rgb_static",), keys=("rel_actions",),
                       goal=GoalSpec("uniform", 1, 32), lang_only=True)
    s = ds[0]
    s["rgb_static"]        # uint8 (T, 3, H, W)
    s["rel_actions"]       # float32 (T, 7)
    s["goal.rgb_static"]   # uint8 (3, H, W), the frame goal_offset rows after the window's last frame
    s["instruction"], s["task"], s["episode"], s["row"]

``resize`` is one (h, w) for every camera or one per camera (``{"rgb_static": (64, 64),
"rgb_gripper": (32, 32)}``); ``goal_cameras`` (default: all) limits which cameras get a goal frame.

The file is opened lazily inside each DataLoader worker (h5py handles cannot cross processes).
Load it through :class:`gevrm_cli.data.shared_batches.SharedDataLoader` (the trainer does): its
workers hand batches over through reused shared memory, where torch's DataLoader spends more
on the transfer than on reading the windows.
A window costs, per camera, one pass over the chunks it touches: each chunk is read from a memory
map of the file, Blosc-decompressed into a reused chunk-sized buffer and split straight into the
(T, 3, H, W) output (:mod:`gevrm_cli.data.chunks`; other codecs go through one hyperslab read per
camera with a chunk cache sized for the window). Low-dim keys come from RAM.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
import torch

from gevrm_cli.data.reader import GevrmFile, set_blosc_threads
from gevrm_cli.errors import ConfigError, DatasetFormatError


@dataclass(frozen=True)
class GoalSpec:
    """Which future frame is the goal: ``offset`` rows after the window's last frame ("fixed"),
    uniform in [min_offset, max_offset] ("uniform"), or the episode's/language window's last frame
    ("last"). Offsets are clipped to the end of the episode (or language window in lang mode)."""

    mode: Literal["uniform", "fixed", "last"] = "uniform"
    """uniform: offset ~ U{min_offset..max_offset} (bridge/SuSIE); fixed: always `offset`; last: the
    language window's (with lang_only) or episode's last frame -- what oracle goals with
    goal_select=final show at evaluation."""
    min_offset: int = 0
    """Smallest goal offset. The defaults are SuSIE's CALVIN relabelling, delta_goals [0, 24) (goals 0-23
    frames ahead, docs/bridge_policy.md §1.4), which GEVRM's policy follows (paper Tab. "Goal-guided policy
    training hyperparameters" = SuSIE's gc_ddpm_bc agent; the paper names no other relabelling)."""
    max_offset: int = 23
    """Largest goal offset (inclusive)."""
    offset: int = 20
    """Offset for mode=fixed."""

    def __post_init__(self) -> None:
        if self.mode not in ("uniform", "fixed", "last"):
            raise ConfigError("goal.mode", self.mode, "must be uniform, fixed or last")
        if self.mode == "uniform" and not 0 <= self.min_offset <= self.max_offset:
            raise ConfigError("goal.min_offset", self.min_offset, "need 0 <= min_offset <= max_offset")
        if self.mode == "fixed" and self.offset < 0:
            raise ConfigError("goal.offset", self.offset, "must be >= 0")


def window_starts(starts: np.ndarray, lengths: np.ndarray, span: int) -> tuple[np.ndarray, np.ndarray]:
    """All (row, episode) where a window of ``span`` rows fits inside the episode."""
    rows, eps = [], []
    for e, (s, n) in enumerate(zip(starts, lengths)):
        k = int(n) - span + 1
        if k > 0:
            rows.append(np.arange(s, s + k, dtype=np.int64))
            eps.append(np.full(k, e, dtype=np.int64))
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(eps)


class WindowDataset(torch.utils.data.Dataset):
    """Windows of consecutive frames from a gevrm HDF5 dataset (see module docstring)."""

    def __init__(
        self,
        path: str | Path,
        window: int = 16,
        stride: int = 1,
        cameras: tuple[str, ...] = ("rgb_static",),
        keys: tuple[str, ...] = ("rel_actions",),
        goal: GoalSpec | None = None,
        resize: tuple[int, int] | dict[str, tuple[int, int]] | None = None,
        lang_only: bool = False,
        episodes: list[int] | np.ndarray | None = None,
        scenes: tuple[str, ...] | None = None,
        seed: int = 0,
        cache_lowdim_mb: float = 512.0,
        decode_threads: int | None = None,
        goal_cameras: tuple[str, ...] | None = None,
    ) -> None:
        if window < 1:
            raise ConfigError("window", window, "must be >= 1")
        if stride < 1:
            raise ConfigError("stride", stride, "must be >= 1")
        self.path = Path(path)
        self.window, self.stride = int(window), int(stride)
        self.cameras, self.keys, self.goal, self.resize = tuple(cameras), tuple(keys), goal, resize
        # a wrist camera is observed, never shown as a goal: decoding its goal frame would be wasted
        self.goal_cameras = self.cameras if goal_cameras is None else tuple(goal_cameras)
        if not set(self.goal_cameras) <= set(self.cameras):
            raise ConfigError("goal_cameras", goal_cameras, f"must be among cameras {self.cameras}")
        self.lang_only, self.seed, self.epoch = lang_only, int(seed), 0
        self.span = (self.window - 1) * self.stride + 1
        self._f: GevrmFile | None = None
        self._pid = os.getpid()
        self._cams: dict[str, h5py.Dataset] = {}
        self.cache_lowdim_mb = cache_lowdim_mb
        # Blosc threads per chunk (None: leave Blosc's default, one thread or $BLOSC_NTHREADS).
        self.decode_threads = decode_threads
        self._lowdim: dict[str, np.ndarray] | None = None
        with GevrmFile(self.path) as f:
            for c in self.cameras:
                if c not in f.cameras:
                    raise DatasetFormatError(
                        self.path, f"no camera {c!r} (has: {', '.join(f.cameras) or 'none'})"
                    )
            for k in self.keys:
                if k not in f.keys:
                    raise DatasetFormatError(self.path, f"no per-frame key {k!r} (has: {', '.join(f.keys)})")
            self.ep_start, self.ep_len = f.episode_starts.copy(), f.episode_lengths.copy()
            self.ep_scene = f.episode_scene
            lang = f.lang
            self.lang_start, self.lang_end, self.lang_ep = (
                lang.start.copy(),
                lang.end.copy(),
                lang.episode.copy(),
            )
            self.lang_ann, self.lang_task = lang.ann, lang.task
            self.stats = f.stats
            n_frames = f.n_frames
        self._build_index(episodes, scenes, n_frames)

    # ---------------------------------------------------------------- index
    def _build_index(self, episodes: Any, scenes: tuple[str, ...] | None, n_frames: int) -> None:
        n_ep = len(self.ep_start)
        keep = np.ones(n_ep, bool)
        reasons = [f"{n_ep} episodes ({n_frames} frames) in {self.path.name}"]
        if episodes is not None:
            sel = np.zeros(n_ep, bool)
            idx = np.asarray(episodes, dtype=np.int64)
            if len(idx) and (idx.min() < 0 or idx.max() >= n_ep):
                raise ConfigError("episodes", list(idx[:5]), f"out of range for {n_ep} episodes")
            sel[idx] = True
            keep &= sel
            reasons.append(f"episode selection keeps {int(keep.sum())}")
        if scenes is not None:
            keep &= np.array([s in scenes for s in self.ep_scene], bool)
            reasons.append(f"scenes {','.join(scenes)} keep {int(keep.sum())}")
        if self.lang_only:
            rows, eps, langs = [], [], []
            for i, (a, b, e) in enumerate(zip(self.lang_start, self.lang_end, self.lang_ep)):
                if not keep[e]:
                    continue
                k = int(b - a) - self.span + 1
                if k > 0:
                    rows.append(np.arange(a, a + k))
                    eps.append(np.full(k, e))
                    langs.append(np.full(k, i))
            self.rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
            self.row_ep = np.concatenate(eps) if eps else np.zeros(0, np.int64)
            self.row_lang = np.concatenate(langs) if langs else np.zeros(0, np.int64)
            longest = int((self.lang_end - self.lang_start).max()) if len(self.lang_start) else 0
            reasons.append(
                f"{len(self.lang_start)} language windows, longest {longest} frames, {len(self.rows)} fit a {self.span}-frame span"
            )
        else:
            idx = np.flatnonzero(keep)
            rows, eps = window_starts(self.ep_start[idx], self.ep_len[idx], self.span)
            self.rows, self.row_ep = rows, idx[eps] if len(eps) else eps
            self.row_lang = self._lang_for_rows()
            longest = int(self.ep_len[idx].max()) if len(idx) else 0
            reasons.append(
                f"window {self.window} x stride {self.stride} = {self.span} frames; longest kept episode {longest}"
            )
        if len(self.rows) == 0:
            raise DatasetFormatError(self.path, "no samples: " + "; ".join(reasons))

    def _lang_for_rows(self) -> np.ndarray:
        """Index of the language window that contains each whole window, -1 if none."""
        out = np.full(len(self.rows), -1, np.int64)
        if len(self.lang_start) == 0:
            return out
        order = np.argsort(self.lang_start, kind="stable")
        ls, le = self.lang_start[order], self.lang_end[order]
        j = np.searchsorted(ls, self.rows, side="right") - 1
        ok = j >= 0
        jj = np.where(ok, j, 0)
        inside = ok & (le[jj] >= self.rows + self.span)
        out[inside] = order[jj[inside]]
        return out

    def __len__(self) -> int:
        return len(self.rows)

    def set_epoch(self, epoch: int) -> None:
        """Reseed goal sampling per epoch (call it like DistributedSampler.set_epoch)."""
        self.epoch = int(epoch)

    # ---------------------------------------------------------------- reading
    def _size(self, camera: str) -> tuple[int, int] | None:
        """The (h, w) ``camera`` is resized to (``resize`` may name one size per camera)."""
        return self.resize.get(camera) if isinstance(self.resize, dict) else self.resize

    def _file(self) -> GevrmFile:
        if self._f is not None and self._pid != os.getpid():
            # A forked DataLoader worker inherited the parent's handles (the parent read a sample
            # first): HDF5 state must not be shared across processes, so this worker opens its own.
            self._f, self._cams, self._lowdim = None, {}, None
        if self._f is None:
            if self.decode_threads is not None:
                set_blosc_threads(self.decode_threads)
            self._pid = os.getpid()
            self._f = GevrmFile(self.path, decode_threads=self.decode_threads)
            self._cams = {c: self._f.open_camera(c, self.span) for c in self.cameras}
            # Low-dim arrays are small next to images: hold them in RAM (per worker) when they fit,
            # so a window costs one read per camera.
            nbytes = sum(self._f.f["frames"][k].nbytes for k in self.keys)
            if self.keys and nbytes <= self.cache_lowdim_mb * 2**20:
                self._lowdim = {k: np.asarray(self._f.read(k), dtype=np.float32) for k in self.keys}
        return self._f

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_f"] = None
        d["_cams"] = {}
        d["_lowdim"] = None
        return d

    def goal_row(self, i: int) -> int:
        row, ep, li = int(self.rows[i]), int(self.row_ep[i]), int(self.row_lang[i])
        last = row + self.span - 1
        end = (
            int(self.lang_end[li]) - 1
            if (self.lang_only and li >= 0)
            else int(self.ep_start[ep] + self.ep_len[ep] - 1)
        )
        g = self.goal
        if g is None:
            return last
        if g.mode == "last":
            return end
        if g.mode == "fixed":
            off = g.offset
        else:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            off = int(rng.integers(g.min_offset, g.max_offset + 1))
        return min(last + off, end)

    def __getitem__(self, i: int) -> dict[str, Any]:
        f = self._file()
        row, ep, li = int(self.rows[i]), int(self.row_ep[i]), int(self.row_lang[i])
        out: dict[str, Any] = {}
        for c in self.cameras:  # (T, 3, H, W)
            out[c] = torch.from_numpy(
                f.read_chw(self._cams[c], row, row + self.span, self.stride, self._size(c))
            )
        for k in self.keys:
            src = (
                self._lowdim[k][row : row + self.span]
                if self._lowdim is not None
                else f.read(k, row, row + self.span)
            )
            out[k] = torch.from_numpy(np.ascontiguousarray(src[:: self.stride], dtype=np.float32))
        if self.goal is not None:
            g = self.goal_row(i)
            out["goal_offset"] = g - (row + self.span - 1)
            for c in self.goal_cameras:  # (3, H, W)
                out[f"goal.{c}"] = torch.from_numpy(f.read_chw(self._cams[c], g, g + 1, 1, self._size(c))[0])
        out["instruction"] = self.lang_ann[li] if li >= 0 else ""
        out["task"] = self.lang_task[li] if li >= 0 else ""
        out["lang_index"] = li
        out["episode"] = ep
        out["row"] = row
        return out
