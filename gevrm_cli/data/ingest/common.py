"""The ingest pipeline shared by every format: parallel readers, one writer, resume, summary.

A format module turns its source into an ordered list of work items and a ``read`` function
that turns one item into a :class:`Block` (done in worker processes: file decoding, resizing and
JPEG encoding are the expensive parts). The main process appends blocks in order and commits
after a block at most every ``COMMIT_EVERY_S``, so ``--resume`` restarts at the first item after
the last commit. How blocks travel from the workers is :mod:`.transfer`.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.codecs import check_codec, encode_frames, resize_frames
from gevrm_cli.data.ingest.blocks import Block
from gevrm_cli.data.ingest.blocks import Piece as Piece  # re-exported: the format modules import it from here
from gevrm_cli.data.ingest.transfer import Held, blocks, spill_dir
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.progress import Progress, ensure

log = logging.getLogger(__name__)

COMMIT_EVERY_S = 0.5


@dataclass
class IngestOptions:
    """Options every ingester understands."""

    out: Path
    cameras: tuple[str, ...] | None = None
    """Cameras to keep (default: all the source has)."""
    resize: tuple[int, int] | None = None
    """(height, width) to resize every camera to; None keeps the source size."""
    codec: str = S.DEFAULT_CODEC
    """none|gzip|lzf|zstd|lz4 (lossless) or jpeg|png (per-frame bytes)."""
    jpeg_quality: int = 95
    chunk_frames: int = S.DEFAULT_CHUNK_FRAMES
    """Frames per HDF5 chunk for lossless cameras: windows read few chunks, single frames stay cheap."""
    workers: int = 0
    """Reader processes (0: read in this process)."""
    skip_bad: bool = False
    """Skip unreadable inputs (listed in the summary) instead of stopping with an error."""
    resume: bool = False
    overwrite: bool = False
    created_by: str = ""

    def __post_init__(self) -> None:
        check_codec(self.codec)
        if self.resize is not None and (len(self.resize) != 2 or min(self.resize) < 8):
            raise ConfigError("--resize", self.resize, "expected HEIGHTxWIDTH with both >= 8, e.g. 128x128")
        if self.workers < 0:
            raise ConfigError("--workers", self.workers, "must be >= 0")
        if self.resume and self.overwrite:
            raise ConfigError("--resume", True, "cannot be combined with --overwrite")

    def writer_kwargs(self) -> dict[str, Any]:
        """The DatasetWriter arguments every ingester takes straight from these options."""
        return {
            "codec": self.codec,
            "jpeg_quality": self.jpeg_quality,
            "chunk_frames": self.chunk_frames,
            "created_by": self.created_by,
            "resume": self.resume,
            "overwrite": self.overwrite,
            "compress_threads": self.workers,
        }


@dataclass
class IngestSummary:
    out: str
    source_format: str
    episodes: int = 0
    frames: int = 0
    windows: int = 0
    cameras: dict[str, str] = field(default_factory=dict)
    bytes: int = 0
    raw_bytes: int = 0
    seconds: float = 0.0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    resumed_from_item: int = 0
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def compression_ratio(self) -> float:
        return self.raw_bytes / self.bytes if self.bytes else 0.0

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["compression_ratio"] = round(self.compression_ratio, 3)
        d["frames_per_s"] = round(self.frames_per_s, 1)
        d["skipped"] = [{"path": p, "reason": r} for p, r in self.skipped]
        return d


def prepare_cameras(cams: dict[str, np.ndarray], opts: IngestOptions) -> dict[str, Any]:
    """Resize and (for jpeg/png) encode in the worker, so the writer only copies bytes."""
    out: dict[str, Any] = {}
    for name, frames in cams.items():
        if opts.cameras is not None and name not in opts.cameras:
            continue
        frames = resize_frames(np.asarray(frames, dtype=np.uint8), opts.resize)
        if opts.codec in ("jpeg", "png"):
            out[name] = {
                "bytes": encode_frames(frames, opts.codec, opts.jpeg_quality),
                "shape": frames.shape[1:],
            }
        else:
            out[name] = frames
    return out


def run_ingest(
    items: Sequence[Any],
    read: Callable[[Any], Block],
    writer: DatasetWriter,
    opts: IngestOptions,
    summary: IngestSummary,
    progress: Progress | None = None,
    total_frames: int | None = None,
    frames_of: Callable[[Any], int] | None = None,
    on_block: Callable[[Block], None] | None = None,
    state: dict[str, Any] | None = None,
    check: Callable[[Block], None] | None = None,
) -> dict[str, Any]:
    """Feed ``items`` through ``read`` into ``writer``; returns the accumulated resume state.
    ``check`` runs in this process on each block before it is written; a DatasetFormatError it
    raises counts as that item's read error (so --skip-bad applies)."""
    progress = ensure(progress)
    t0 = time.perf_counter()
    state = dict(state or {})
    start = int((writer.resume_state or {}).get("next_item", 0))
    if writer.resume_state:
        state.update(writer.resume_state.get("user", {}))
        summary.skipped.extend(tuple(s) for s in writer.resume_state.get("skipped", []))
        summary.raw_bytes = int(writer.resume_state.get("raw_bytes", 0))
    summary.resumed_from_item = start
    remaining = items[start:]
    total = total_frames if total_frames is not None else None
    progress.start(total, f"ingest {summary.source_format}")
    if start and frames_of is not None and total is not None:
        progress.advance(sum(frames_of(it) for it in items[:start]))
    # Test hook: slow every item down so a test can kill the ingest mid-run.
    delay = float(os.environ.get("GEVRM_TEST_ITEM_DELAY", "0") or 0)
    folder = spill_dir(opts.out) if opts.workers > 0 and len(remaining) > 1 else None
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
    prev: Held | None = None
    last_commit = time.monotonic()
    try:
        for i, (blk, held) in enumerate(blocks(remaining, read, opts.workers, folder), start=start):
            if delay:
                time.sleep(delay)
            if prev is not None:  # the previous block is written: its files and slots can go
                _release(prev, writer)
            prev = held
            if isinstance(blk, Block) and check is not None:
                try:
                    check(blk)
                except DatasetFormatError as e:
                    blk = e
            if isinstance(blk, BaseException):
                if isinstance(blk, DatasetFormatError) and opts.skip_bad:
                    summary.skipped.append((blk.path, blk.problem))
                    if writer._ep_start is not None:
                        writer.end_episode()
                    writer.commit(
                        {
                            "next_item": i + 1,
                            "user": state,
                            "skipped": summary.skipped,
                            "raw_bytes": summary.raw_bytes,
                        }
                    )
                    continue
                raise blk
            summary.skipped.extend(blk.skipped)
            n = 0
            for piece in blk.pieces:
                if piece.new_episode or writer._ep_start is None:
                    if writer._ep_start is not None:
                        writer.end_episode()
                    writer.begin_episode(piece.source, piece.scene)
                row0 = writer.n_frames
                writer.append(piece.frames, piece.cameras)
                for s, e, ann, task in piece.lang:
                    writer.add_lang(writer.n_episodes, row0 + s, row0 + e, ann, task)
                n += len(next(iter(piece.frames.values()))) if piece.frames else 0
                summary.raw_bytes += sum(np.asarray(v).nbytes for v in piece.frames.values())
                for v in piece.cameras.values():
                    if isinstance(v, dict):
                        h, w, c = v["shape"]
                        summary.raw_bytes += len(v["bytes"]) * h * w * c
                    else:
                        summary.raw_bytes += np.asarray(v).nbytes
            if blk.end_episode and writer._ep_start is not None:
                writer.end_episode()
            if on_block is not None:
                on_block(blk)
            # A commit (HDF5 flush, index rows, sidecar) is costly for the writer with short items
            # (bench/README.md §2.6). Committing every COMMIT_EVERY_S bounds what a kill loses to
            # that much work (the test hook's slow items commit every time).
            now = time.monotonic()
            if delay or now - last_commit >= COMMIT_EVERY_S or i == start + len(remaining) - 1:
                writer.commit(
                    {
                        "next_item": i + 1,
                        "user": state,
                        "skipped": summary.skipped,
                        "raw_bytes": summary.raw_bytes,
                    }
                )
                last_commit = now
            progress.advance(n)
        if prev is not None:
            _release(prev, writer)
    except BaseException:
        writer.abort()
        raise
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
    summary.seconds = time.perf_counter() - t0
    return state


def _release(held: Held, writer: DatasetWriter) -> None:
    if held.slots:
        writer.wait_chunks()  # compression threads may still read the slot; a worker reuses it at once
    held.release()


def finish_summary(summary: IngestSummary, path: Path) -> IngestSummary:
    from gevrm_cli.data.reader import open_dataset

    with open_dataset(path) as ds:
        summary.episodes = ds.n_episodes
        summary.frames = ds.n_frames
        summary.windows = len(ds.lang)
        summary.cameras = {
            c: f"{i['height']}x{i['width']} {i['codec']}" for c in ds.cameras for i in [ds.camera_info(c)]
        }
    summary.bytes = path.stat().st_size
    return summary
