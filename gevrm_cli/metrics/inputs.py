"""Read generated and reference videos for scoring, a few videos at a time.

Three input kinds, each a ``VideoSource`` of N uint8 videos (T, H, W, 3):

* a generated-goals HDF5 (``format="gevrm-generated"``, the contract in the brief / data.schema):
  datasets ``generated`` and ``reference`` side by side, plus ``instruction``/``task``/``episode``/
  ``start`` per video and the ``condition_frames`` attr;
* a folder of videos: ``*.mp4``/``*.avi``/… files (read with cv2, lossy), or one sub-folder of
  frame images per video, or plain image files (each a one-frame "goal image" video);
* a second generated-goals HDF5 given as the reference (its ``reference`` dataset if present,
  else its ``generated``).

Pairs are matched by index (HDF5) or by sorted name (folders, names must agree).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gevrm_cli.errors import DatasetFormatError

try:  # the data layer owns these names; fall back to the contract's spelling if it is not there yet
    from gevrm_cli.data.schema import (
        GEN_EPISODE,
        GEN_GENERATED,
        GEN_INSTRUCTION,
        GEN_REFERENCE,
        GEN_TASK,
        GENERATED_FORMAT,
    )
except ImportError:  # pragma: no cover
    GENERATED_FORMAT, GEN_GENERATED, GEN_REFERENCE = "gevrm-generated", "generated", "reference"
    GEN_INSTRUCTION, GEN_TASK, GEN_EPISODE = "instruction", "task", "episode"

log = logging.getLogger(__name__)

VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
LOSSLESS_IMAGE_EXTS = (".png", ".bmp")


@dataclass
class VideoSource:
    """N videos of one shape. ``read(i, j)`` returns uint8 (j−i, T, H, W, 3)."""

    path: Path
    kind: str
    """"hdf5:<dataset>", "videos", "frame-folders" or "images"."""
    n: int
    shape: tuple[int, int, int]
    """(T, H, W)."""
    names: list[str]
    lossy: str | None = None
    """Why the pixels are not exact (a lossy codec), or None."""
    condition_frames: int | None = None
    info: dict[str, list] = field(default_factory=dict)
    """Per-video metadata (instruction, task, episode) when the file has it."""
    attrs: dict[str, object] = field(default_factory=dict)

    def read(self, i: int, j: int) -> np.ndarray:  # overridden
        raise NotImplementedError

    def describe(self) -> dict[str, object]:
        t, h, w = self.shape
        return {
            "path": str(self.path),
            "kind": self.kind,
            "videos": self.n,
            "frames": t,
            "height": h,
            "width": w,
            "lossy": self.lossy,
        }


class H5Source(VideoSource):
    def __init__(self, path: Path, key: str, f: object) -> None:
        import h5py

        ds = f[key]
        if not isinstance(ds, h5py.Dataset):
            raise DatasetFormatError(path, f"/{key} is not a dataset")
        if ds.dtype != np.uint8:
            raise DatasetFormatError(
                path, f"/{key} has dtype {ds.dtype}, expected uint8 frames (N, T, H, W, 3)"
            )
        if ds.ndim != 5 or ds.shape[-1] != 3:
            raise DatasetFormatError(path, f"/{key} has shape {ds.shape}, expected (N, T, H, W, 3)")
        info = {}
        for k in (GEN_INSTRUCTION, GEN_TASK, GEN_EPISODE):
            if k in f and len(f[k]) == ds.shape[0]:
                vals = f[k][()]
                info[k] = [
                    v.decode() if isinstance(v, bytes) else v.item() if hasattr(v, "item") else v
                    for v in vals
                ]
        cond = f.attrs.get("condition_frames")
        attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
        super().__init__(
            path=path,
            kind=f"hdf5:{key}",
            n=int(ds.shape[0]),
            shape=tuple(int(s) for s in ds.shape[1:4]),
            names=[str(i) for i in range(ds.shape[0])],
            condition_frames=None if cond is None else int(cond),
            info=info,
            attrs={k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in attrs.items()},
        )
        self._ds = ds

    def read(self, i: int, j: int) -> np.ndarray:
        return np.asarray(self._ds[i:j])


def open_generated(path: Path, key: str | None = None) -> tuple[object, H5Source | None, H5Source | None]:
    """Open a generated-goals HDF5; return (h5 file, generated source, reference source or None)."""
    try:
        import hdf5plugin  # noqa: F401 - registers zstd/lz4 filters the writer may have used
    except ImportError:  # pragma: no cover
        pass
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetFormatError(path, f"cannot be opened as HDF5 ({e})") from e
    fmt = f.attrs.get("format")
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    if fmt != GENERATED_FORMAT:
        f.close()
        raise DatasetFormatError(
            path, f"format attr is {fmt!r}, expected {GENERATED_FORMAT!r} (a file from `gevrm generate`)"
        )
    gen = H5Source(path, GEN_GENERATED, f) if GEN_GENERATED in f else None
    ref = H5Source(path, GEN_REFERENCE, f) if GEN_REFERENCE in f else None
    if gen is None and ref is None:
        f.close()
        raise DatasetFormatError(path, f"has neither /{GEN_GENERATED} nor /{GEN_REFERENCE}")
    return f, gen, ref


class FolderSource(VideoSource):
    """Videos in a folder: video files, frame sub-folders, or single images (one-frame videos)."""

    def __init__(self, path: Path) -> None:
        import cv2

        self._cv2 = cv2
        entries = sorted(p for p in path.iterdir() if not p.name.startswith("."))
        videos = [p for p in entries if p.is_file() and p.suffix.lower() in VIDEO_EXTS]
        images = [p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_EXTS]
        dirs = [p for p in entries if p.is_dir()]
        if videos:
            kind, items, lossy = "videos", videos, f"{videos[0].suffix.lower()} video files (lossy codec)"
        elif dirs:
            kind, items = "frame-folders", dirs
            exts = {q.suffix.lower() for d in dirs for q in d.iterdir() if q.suffix.lower() in IMAGE_EXTS}
            lossy_exts = sorted(exts - set(LOSSLESS_IMAGE_EXTS))
            lossy = f"{', '.join(lossy_exts)} frames (lossy codec)" if lossy_exts else None
        elif images:
            kind, items = "images", images
            lossy_exts = sorted({p.suffix.lower() for p in images} - set(LOSSLESS_IMAGE_EXTS))
            lossy = f"{', '.join(lossy_exts)} images (lossy codec)" if lossy_exts else None
        else:
            raise DatasetFormatError(
                path, f"holds no videos ({', '.join(VIDEO_EXTS)}), frame folders or images"
            )
        self._items = items
        first = self._load(0)
        super().__init__(
            path=path,
            kind=kind,
            n=len(items),
            shape=tuple(first.shape[:3]),
            names=[p.stem if p.is_file() else p.name for p in items],
            lossy=lossy,
        )

    def _frames_of(self, p: Path) -> list[Path]:
        frames = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_EXTS)
        if not frames:
            raise DatasetFormatError(p, "frame folder holds no images")
        return frames

    def _image(self, p: Path) -> np.ndarray:
        img = self._cv2.imread(str(p), self._cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetFormatError(p, "cannot be read as an image")
        return img[:, :, ::-1]  # BGR → RGB

    def _load(self, i: int) -> np.ndarray:
        p = self._items[i]
        if p.is_dir():
            frames = [self._image(q) for q in self._frames_of(p)]
        elif p.suffix.lower() in IMAGE_EXTS:
            frames = [self._image(p)]
        else:
            cap = self._cv2.VideoCapture(str(p))
            frames = []
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                frames.append(img[:, :, ::-1])
            cap.release()
            if not frames:
                raise DatasetFormatError(p, "cannot be decoded as a video (no frames)")
        shapes = {f.shape for f in frames}
        if len(shapes) != 1:
            raise DatasetFormatError(p, f"frames differ in size: {sorted(shapes)}")
        return np.ascontiguousarray(np.stack(frames))  # (T, H, W, 3) uint8

    def read(self, i: int, j: int) -> np.ndarray:
        out = []
        for k in range(i, j):
            v = self._load(k)
            if v.shape[:3] != self.shape:
                raise DatasetFormatError(
                    self._items[k], f"has shape {v.shape[:3]} (T, H, W), the first video has {self.shape}"
                )
            out.append(v)
        return np.stack(out)


@dataclass
class Inputs:
    """A generated/reference pair of sources, checked to match, plus what must be closed afterwards."""

    generated: VideoSource
    reference: VideoSource
    handles: list = field(default_factory=list)

    def close(self) -> None:
        for h in self.handles:
            h.close()


def _open_any(path: Path, role: str) -> tuple[object | None, VideoSource]:
    if not path.exists():
        raise DatasetFormatError(path, "does not exist")
    if path.is_dir():
        return None, FolderSource(path)
    f, gen, ref = open_generated(path)
    # As the generated side a file gives its /generated; as the reference side its /reference (else /generated).
    src = (gen or ref) if role == "generated" else (ref or gen)
    return f, src


def open_inputs(generated: Path, reference: Path | None = None) -> Inputs:
    """Open the two sides and check they pair up (same count and shape, matching names for folders)."""
    for p in (generated, reference):
        if p is not None and not p.exists():
            raise DatasetFormatError(p, "does not exist")
    handles = []
    try:
        if reference is None:
            if generated.is_dir():
                raise DatasetFormatError(
                    generated, "a folder needs --reference (a folder or file of ground-truth videos)"
                )
            f, gen, ref = open_generated(generated)
            handles.append(f)
            if gen is None or ref is None:
                missing = GEN_GENERATED if gen is None else GEN_REFERENCE
                raise DatasetFormatError(
                    generated, f"has no /{missing}; pass the other side with --reference"
                )
        else:
            f, gen = _open_any(generated, "generated")
            handles.append(f)
            f2, ref = _open_any(reference, "reference")
            handles.append(f2)
        handles = [h for h in handles if h is not None]
        if gen.n != ref.n:
            raise DatasetFormatError(
                ref.path, f"has {ref.n} videos but {gen.path} has {gen.n}; counts must match"
            )
        if gen.shape != ref.shape:
            raise DatasetFormatError(
                ref.path,
                f"videos are {ref.shape} (T, H, W) but generated ones are {gen.shape}; shapes must match",
            )
        if gen.kind in ("videos", "frame-folders", "images") and ref.kind in (
            "videos",
            "frame-folders",
            "images",
        ):
            bad = next(((a, b) for a, b in zip(gen.names, ref.names) if a != b), None)
            if bad is not None:
                raise DatasetFormatError(
                    ref.path, f"names do not pair up with {gen.path}: {bad[0]!r} vs {bad[1]!r}"
                )
        if gen.n == 0:
            raise DatasetFormatError(gen.path, "holds no videos")
        return Inputs(gen, ref, handles)
    except BaseException:
        for h in handles:
            if h is not None:
                h.close()
        raise
