"""Helpers shared by the one-episode-per-work-item ingesters (Bridge raw/numpy/RLDS, teleop,
LeRobot): image decoding that catches truncation, a per-camera frame-size check that names the
bad trajectory, per-block counters kept in the resume state, and the summary's empty-instruction
count. The pipeline itself (workers, writer, resume) is common.py's run_ingest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.codecs import imdecode_rgb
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
    img = imdecode_rgb(np.frombuffer(data, np.uint8))
    if img is None:
        raise DatasetFormatError(source, "corrupt JPEG (cannot be decoded)")
    return img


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


class SizeCheck:
    """Checks every block's camera sizes against the first written ones, in the writer process as
    blocks arrive (so no item is read twice to learn the sizes): a size change is an error naming
    that trajectory, not the output file. Off with --resize (every frame then has one size)."""

    def __init__(self, writer: DatasetWriter, opts: IngestOptions) -> None:
        self.enabled = opts.resize is None
        self.sizes: dict[str, tuple[int, ...]] = {}
        for name, ds in writer.f[S.CAMERAS].items():  # a resumed output already fixes them
            a = ds.attrs
            self.sizes[name] = (int(a["height"]), int(a["width"]), int(a.get("channels", 3)))

    def __call__(self, blk: Block) -> None:
        if not self.enabled:
            return
        seen: dict[str, tuple[int, ...]] = {}
        for piece in blk.pieces:
            for cam, shape in camera_sizes(Block([piece])).items():
                want = self.sizes.get(cam) or seen.get(cam)
                if want is not None and shape != want:
                    raise DatasetFormatError(
                        piece.source,
                        f"camera {cam} frames are {shape[0]}x{shape[1]}x{shape[2]}, the first episode's are "
                        f"{want[0]}x{want[1]}x{want[2]}; one file holds one size per camera (pass --resize HxW)",
                    )
                seen.setdefault(cam, shape)
        for cam, shape in seen.items():  # only a block that passed sets the reference
            self.sizes.setdefault(cam, shape)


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
        run_ingest(
            items,
            read,
            writer,
            opts,
            summary,
            progress,
            total_frames=total,
            frames_of=frames_of,
            on_block=on_block,
            state={"counts": counts},
            check=SizeCheck(writer, opts),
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
    writer.flush_rows()
    anns = writer.f[S.LANG]["ann"][...]
    empty = sum(1 for a in anns if not (a.decode() if isinstance(a, bytes) else str(a)).strip())
    summary.extra["empty_instructions"] = empty
    for k in sorted(counts):
        summary.extra[k] = counts[k]
    if empty:
        summary.notes.append(f"{empty} episode(s) have no instruction (empty window kept; {hint})")
    return writer.finalize()
