"""Helpers shared by the one-episode-per-work-item ingesters (Bridge raw/numpy/RLDS, teleop,
LeRobot): image decoding that catches truncation, a per-camera frame-size check that names the
bad trajectory, per-block counters kept in the resume state, and the summary's empty-instruction
count. The pipeline itself (workers, writer, resume) is common.py's run_ingest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.ingest.common import Block, IngestOptions, IngestSummary, run_ingest
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.progress import Progress


def read_jpeg(path: Path) -> np.ndarray:
    """RGB uint8 (H, W, 3); a truncated or corrupt JPEG is a DatasetFormatError naming the file."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetFormatError(path, f"cannot read: {e.strerror}") from None
    return decode_jpeg_bytes(data, path)


def decode_jpeg_bytes(data: bytes, source: str | Path) -> np.ndarray:
    # libjpeg decodes a truncated file with a warning and grey fill: check the markers ourselves.
    if data[:2] != b"\xff\xd8" or data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise DatasetFormatError(source, "truncated or corrupt JPEG (missing start/end marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetFormatError(source, "corrupt JPEG (cannot be decoded)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def stack_frames(frames: list[np.ndarray], source: str | Path) -> np.ndarray:
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise DatasetFormatError(source, f"frames of different sizes: {sorted(shapes)}")
    return np.stack(frames)


def camera_sizes(blk: Block) -> dict[str, tuple[int, ...]]:
    """(H, W, C) of every camera in a block's first piece."""
    if not blk.pieces:
        return {}
    return {
        k: tuple(v["shape"]) if isinstance(v, dict) else tuple(np.shape(v)[1:])
        for k, v in blk.pieces[0].cameras.items()
    }


def probe_sizes(items: list[Any], read: Any, opts: IngestOptions) -> dict[str, tuple[int, ...]] | None:
    """Camera sizes of the first readable item (read once more, in this process), so every later
    item can be checked in its worker and a size change is an error naming that trajectory, not
    the output file. None with --resize (every frame then has one size) or if nothing reads."""
    if opts.resize is not None:
        return None
    for item in items[:3]:
        try:
            sizes = camera_sizes(read(item))
        except DatasetFormatError:
            continue
        if sizes:
            return sizes
    return None


class SizeCheckedRead:
    """``read`` followed by a check against the probed camera sizes (picklable for workers)."""

    def __init__(self, read: Any, sizes: dict[str, tuple[int, ...]] | None) -> None:
        self.read, self.sizes = read, sizes

    def __call__(self, item: Any) -> Block:
        blk = self.read(item)
        for piece in blk.pieces if self.sizes else []:
            for cam, shape in camera_sizes(Block([piece])).items():
                want = self.sizes.get(cam)
                if want is not None and shape != want:
                    raise DatasetFormatError(
                        piece.source,
                        f"camera {cam} frames are {shape[0]}x{shape[1]}x{shape[2]}, the first episode's are "
                        f"{want[0]}x{want[1]}x{want[2]}; one file holds one size per camera (pass --resize HxW)",
                    )
        return blk


def run_with_counts(
    items: list[Any],
    read: Any,
    writer: DatasetWriter,
    opts: IngestOptions,
    summary: IngestSummary,
    progress: Progress | None,
    total: int | None = None,
    frames_of: Any = None,
) -> dict[str, int]:
    """run_ingest plus per-block counters kept in the resume state (so a resumed ingest reports
    the same numbers as an uninterrupted one) and a per-camera frame-size check."""
    # The writer's saved user state is what run_ingest restores; mutate that same dict.
    prev = ((writer.resume_state or {}).get("user") or {}).get("counts")
    counts: dict[str, int] = prev if isinstance(prev, dict) else {}

    def on_block(blk: Block) -> None:
        for k, v in blk.info.get("counts", {}).items():
            counts[k] = counts.get(k, 0) + int(v)

    try:
        checked = SizeCheckedRead(read, probe_sizes(items, read, opts))
        run_ingest(
            items,
            checked,
            writer,
            opts,
            summary,
            progress,
            total_frames=total,
            frames_of=frames_of,
            on_block=on_block,
            state={"counts": counts},
        )
    except BaseException:
        writer.abort()
        raise
    return counts


def finalize_with_counts(
    writer: DatasetWriter,
    summary: IngestSummary,
    counts: dict[str, int],
    hint: str = "--instruction-from-path derives one from the task folder",
) -> Path:
    """Finalize and fill ``summary.extra`` (empty instructions are counted from the written table)."""
    anns = writer.f[S.LANG]["ann"][...]
    empty = sum(1 for a in anns if not (a.decode() if isinstance(a, bytes) else str(a)).strip())
    summary.extra["empty_instructions"] = empty
    for k in sorted(counts):
        summary.extra[k] = counts[k]
    if empty:
        summary.notes.append(f"{empty} episode(s) have no instruction (empty window kept; {hint})")
    return writer.finalize()
