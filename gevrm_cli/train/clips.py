"""Fixed-length video clips (+ their instruction) from a gevrm HDF5 dataset, for VAE and planner training.

``VideoClips`` indexes every clip start once at construction (no frames are read), opens the HDF5
file lazily in each DataLoader worker, and returns float videos in [-1, 1] resized the way
Open-Sora's ``resize_crop`` transform does (cover the target size, centre crop; docs/opensora.md §5).

    clips = VideoClips("mini.h5", frames=17, size=64, source="lang")
    item = clips[0]   # {"video": (3, 17, 64, 64) float32, "text": "open the drawer", "episode": 0, "start": 12}
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from gevrm_cli.data.reader import GevrmFile, open_dataset
from gevrm_cli.errors import ConfigError


@dataclasses.dataclass
class ClipsConfig:
    """Which clips to cut from the dataset."""

    camera: str = "rgb_static"
    """Camera whose frames make the video."""
    frames: int = 17
    """Pixel frames per clip (legal VAE counts: 1 + 4k within 17-frame chunks; GEVRM: 51)."""
    frame_interval: int = 1
    """Take every k-th frame (GEVRM test table: 1)."""
    stride: int = 4
    """Rows between consecutive clip starts."""
    size: int = 64
    """Square output size in pixels (GEVRM: 256)."""
    source: Literal["lang", "episodes"] = "lang"
    """Clips inside language windows (with their instruction) or anywhere in an episode (text '')."""
    extend_past_window: bool = True
    """A language window shorter than a clip may continue into the rest of its episode."""
    hold_past_window: bool = False
    """Frames of a clip past its language window repeat the window's last frame (the subtask held
    done) instead of showing the expert's next subtask; every start inside the window is a clip. A
    planner conditioned on one instruction then ends its plans where that subtask ends, on the frame
    a policy trained with ``goal.mode: last`` calls the goal (source ``lang`` only)."""
    max_clips: int | None = None
    """Keep at most this many clips (evenly spaced; for quick runs)."""

    def __post_init__(self) -> None:
        for name in ("frames", "frame_interval", "stride", "size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"data.{name}", getattr(self, name), "must be >= 1")
        if self.hold_past_window and self.source != "lang":  # episodes have no window to hold
            raise ConfigError("clips.hold_past_window", True, f"needs clips.source=lang (got {self.source})")


def resize_crop(video: torch.Tensor, size: int) -> torch.Tensor:
    """(T, H, W, 3) uint8 → (3, T, size, size) float in [-1, 1]: cover, centre crop (Open-Sora resize_crop)."""
    x = video.permute(0, 3, 1, 2).float()  # (T, 3, H, W)
    h, w = x.shape[-2:]
    s = size / min(h, w)
    nh, nw = max(size, round(h * s)), max(size, round(w * s))
    if (nh, nw) != (h, w):
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=nh < h)
    top, left = (nh - size) // 2, (nw - size) // 2
    x = x[:, :, top : top + size, left : left + size]
    return (x / 127.5 - 1.0).clamp(-1, 1).permute(1, 0, 2, 3).contiguous()  # (3, T, size, size)


def evenly_spaced(n: int, k: int) -> np.ndarray:
    """Indices of ``k`` of ``n`` items spread evenly, first and last included (``max_clips``' pick)."""
    return np.linspace(0, n - 1, k).round().astype(int)


class VideoClips(Dataset):
    """Clips of ``cfg.frames`` frames; item = dict(video, text, task, episode, start)."""

    def __init__(self, path: str | Path, cfg: ClipsConfig, episodes: list[int] | None = None) -> None:
        self.path, self.cfg = str(path), cfg
        self._file: GevrmFile | None = None
        self._pid = -1
        span = (cfg.frames - 1) * cfg.frame_interval + 1  # rows covered by one clip
        with open_dataset(path) as ds:
            if cfg.camera not in ds.cameras:
                raise ConfigError(
                    "data.camera", cfg.camera, f"not in {path} (cameras: {', '.join(ds.cameras)})"
                )
            ep_start, ep_len = ds.episode_starts, ds.episode_lengths
            keep_ep = set(range(len(ep_start))) if episodes is None else set(episodes)
            starts: list[int] = []
            holds: list[int] = []  # last row a clip may show (later frames repeat it)
            eps: list[int] = []
            texts: list[str] = []
            tasks: list[str] = []
            report: dict[str, int] = {"episodes": len(ep_start), "after episode filter": len(keep_ep)}
            if cfg.source == "lang":
                lang = ds.lang
                report["language windows"] = len(lang)
                n_win = 0
                for i in range(len(lang)):
                    e = int(lang.episode[i])
                    if e not in keep_ep:
                        continue
                    n_win += 1
                    a, b = int(lang.start[i]), int(lang.end[i])
                    limit = int(ep_start[e] + ep_len[e]) if cfg.extend_past_window else b
                    # a clip must start inside the window and fit (held clips always fit)
                    last = b - 1 if cfg.hold_past_window else min(b - 1, limit - span)
                    for s in range(a, last + 1, cfg.stride):
                        starts.append(s)
                        holds.append(b - 1 if cfg.hold_past_window else s + span - 1)
                        eps.append(e)
                        texts.append(lang.ann[i])
                        tasks.append(lang.task[i])
                report["windows in selected episodes"] = n_win
            else:
                for e in sorted(keep_ep):
                    a, n = int(ep_start[e]), int(ep_len[e])
                    for s in range(a, a + n - span + 1, cfg.stride):
                        starts.append(s)
                        holds.append(s + span - 1)
                        eps.append(e)
                        texts.append("")
                        tasks.append("")
            report[f"clips of {span} rows that fit"] = len(starts)
        if cfg.max_clips is not None and len(starts) > cfg.max_clips:
            pick = evenly_spaced(len(starts), cfg.max_clips)
            starts, eps, holds = [starts[i] for i in pick], [eps[i] for i in pick], [holds[i] for i in pick]
            texts, tasks = [texts[i] for i in pick], [tasks[i] for i in pick]
        self.starts = np.asarray(starts, dtype=np.int64)
        self.holds = np.asarray(holds, dtype=np.int64)
        self.episodes = np.asarray(eps, dtype=np.int64)
        self.texts, self.tasks = texts, tasks
        self._report = report

    def keep(self, idx: Sequence[int] | np.ndarray) -> None:
        """Narrow the selection to clips ``idx`` (in that order), e.g. a subset of a training selection
        that ``max_clips`` or an episode filter at construction would pick differently."""
        idx = np.asarray(idx, dtype=np.int64)
        self.starts, self.holds, self.episodes = self.starts[idx], self.holds[idx], self.episodes[idx]
        self.texts, self.tasks = [self.texts[i] for i in idx], [self.tasks[i] for i in idx]

    def selection_report(self) -> str:
        """How each filter narrowed the data (shown when nothing is left)."""
        return f"{self.path}: " + ", ".join(f"{k}: {v}" for k, v in self._report.items())

    def __len__(self) -> int:
        return len(self.starts)

    def _ds(self) -> GevrmFile:
        if self._file is None or self._pid != os.getpid():  # one handle per worker process
            self._file, self._pid = open_dataset(self.path), os.getpid()
        return self._file

    def _clip_rows(self, start: int, hold: int) -> np.ndarray:
        c = self.cfg
        return np.minimum(
            np.arange(start, start + (c.frames - 1) * c.frame_interval + 1, c.frame_interval), hold
        )

    def rows(self, i: int) -> np.ndarray:
        """Dataset rows of clip ``i``'s frames, in order (a held clip repeats its last row)."""
        return self._clip_rows(int(self.starts[i]), int(self.holds[i]))

    def read_video(self, start: int, hold: int | None = None) -> np.ndarray:
        """uint8 (T, H, W, 3) of the clip starting at row ``start``; rows after ``hold`` repeat it."""
        c = self.cfg
        stop = start + (c.frames - 1) * c.frame_interval + 1
        if hold is None or hold >= stop - 1:
            return self._ds().read_frames(c.camera, start, stop, c.frame_interval)
        frames = self._ds().read_frames(c.camera, start, hold + 1, 1)
        return frames[self._clip_rows(start, hold) - start]

    def read_rows(self, rows: np.ndarray) -> torch.Tensor:
        """(N, 3, size, size) in [-1, 1]: the frames of sorted, distinct dataset ``rows``, resized as
        clips are. Rows at most 4 clip frames apart share one contiguous read."""
        if len(rows) == 0:
            return torch.empty(0, 3, self.cfg.size, self.cfg.size)
        runs = np.split(rows, np.flatnonzero(np.diff(rows) > 4 * self.cfg.frame_interval) + 1)
        out = []
        for run in runs:
            raw = self._ds().read_frames(self.cfg.camera, int(run[0]), int(run[-1]) + 1, 1)
            out.append(resize_crop(torch.from_numpy(raw[run - run[0]]), self.cfg.size))
        return torch.cat(out, dim=1).permute(1, 0, 2, 3)

    def __getitem__(self, i: int) -> dict[str, Any]:
        start = int(self.starts[i])
        raw = self.read_video(start, int(self.holds[i]))
        video = resize_crop(torch.from_numpy(np.ascontiguousarray(raw)), self.cfg.size)
        return {
            "video": video,  # (3, T, H, W) in [-1, 1]
            "text": self.texts[i],
            "task": self.tasks[i],
            "episode": int(self.episodes[i]),
            "start": start,
        }

    def __getstate__(self) -> dict[str, Any]:  # h5py handles do not cross process boundaries
        d = dict(self.__dict__)
        d["_file"], d["_pid"] = None, -1
        return d
