"""Re-encode a gevrm HDF5 dataset with another camera codec, keeping everything else.

    convert_dataset("calvin_d.h5", "calvin_d_gzip.h5", "gzip")   # opens without hdf5plugin

Cameras are decoded and re-encoded (and re-chunked with ``chunk_frames``); every other dataset,
group and attribute is copied as it is, except that arrays stored with a filter get the lossless
filter of the new codec, so a ``gzip``, ``none``, ``jpeg`` or ``png`` output needs no plugin at all
(``jpeg``/``png`` files keep their low-dim arrays in gzip). The output is written as
``<out>.partial`` and renamed at the end; ``verify=True`` reopens it and compares every array with
the source (camera frames exactly for lossless codecs, PSNR for jpeg).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gevrm_cli.data import schema as S
from gevrm_cli.data.codecs import check_codec, decode_image, encode_frames, filter_kwargs
from gevrm_cli.data.filters import plugin_filters
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.progress import Progress, ensure

_BLOCK_BYTES = 64 * 2**20  # rows per copy step: about this many decoded bytes


def lowdim_filter(codec: str) -> str:
    """The filter for non-camera arrays: the camera codec if it is a filter, else portable gzip."""
    return codec if codec in S.LOSSLESS_CODECS else "gzip"


def _block_rows(row_bytes: int, chunk: int = 1) -> int:
    rows = max(1, _BLOCK_BYTES // max(1, row_bytes))
    return max(chunk, rows - rows % max(1, chunk))


def _read_frames(ds: h5py.Dataset, a: int, b: int) -> np.ndarray:
    b = min(b, ds.shape[0])
    if ds.dtype == np.uint8:
        return ds[a:b]
    return np.stack([decode_image(ds[i]) for i in range(a, b)])


def _copy_array(src: h5py.Dataset, parent: h5py.Group, name: str, codec: str) -> None:
    """Copy one non-camera dataset; arrays that had a filter get ``lowdim_filter(codec)``."""
    if src.chunks is None or not src.id.get_create_plist().get_nfilters():
        parent.copy(src, name)  # contiguous or unfiltered: byte-for-byte, attributes included
        return
    dst = parent.create_dataset(
        name,
        shape=src.shape,
        dtype=src.dtype,
        maxshape=src.maxshape,
        chunks=src.chunks,
        **filter_kwargs(lowdim_filter(codec)),
    )
    row = int(np.prod(src.shape[1:])) * src.dtype.itemsize if src.ndim else 1
    step = _block_rows(row, src.chunks[0])
    for a in range(0, src.shape[0], step):
        dst[a : a + step] = src[a : a + step]
    dst.attrs.update(dict(src.attrs))


def _copy_camera(
    src: h5py.Dataset,
    parent: h5py.Group,
    name: str,
    codec: str,
    quality: int,
    chunk_frames: int,
    bar: Any,
) -> None:
    n = src.shape[0]
    h, w = int(src.attrs["height"]), int(src.attrs["width"])
    c = int(src.attrs.get("channels", 3))
    if codec in ("jpeg", "png"):
        dst = parent.create_dataset(
            name, (n,), dtype=h5py.vlen_dtype(np.uint8), maxshape=(None,), chunks=(64,)
        )
    else:
        dst = parent.create_dataset(
            name,
            (n, h, w, c),
            dtype=np.uint8,
            maxshape=(None, h, w, c),
            chunks=(min(chunk_frames, max(n, 1)), h, w, c),
            **filter_kwargs(codec),
        )
    step = _block_rows(h * w * c, chunk_frames)
    for a in range(0, n, step):
        b = min(n, a + step)
        frames = _read_frames(src, a, b)
        if codec in ("jpeg", "png"):
            for i, buf in enumerate(encode_frames(frames, codec, quality)):
                dst[a + i] = buf
        else:
            dst[a:b] = frames
        bar.advance(b - a)
    dst.attrs.update(dict(src.attrs))
    dst.attrs.update({"codec": codec, "quality": quality, "height": h, "width": w, "channels": c})


def _source_chunk_frames(f: h5py.File) -> int:
    for ds in f[S.CAMERAS].values():
        if ds.dtype == np.uint8 and ds.chunks:
            return int(ds.chunks[0])
    return S.DEFAULT_CHUNK_FRAMES


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float32) - b.astype(np.float32)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def _flat(ds: h5py.Dataset) -> list[Any]:
    """Values of a string / variable-length dataset as comparable Python objects."""
    return [v.tobytes() if isinstance(v, np.ndarray) else v for v in np.asarray(ds[()]).reshape(-1)]


def verify_conversion(src: Path, out: Path, codec: str) -> dict[str, Any]:
    """Compare ``out`` with ``src``: every non-camera array and attribute equal; camera frames
    equal for lossless codecs. Returns ``{"ok", "problems", "psnr"}`` (PSNR per camera, dB)."""
    problems: list[str] = []
    psnr: dict[str, float] = {}
    with h5py.File(src, "r") as a, h5py.File(out, "r") as b:
        names: list[str] = []
        a.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for name in names:
            if name not in b:
                problems.append(f"{name}: missing in the output")
                continue
            x, y = a[name], b[name]
            if x.shape != y.shape and not name.startswith(S.CAMERAS + "/"):
                problems.append(f"{name}: shape {y.shape}, source {x.shape}")
                continue
            if name.startswith(S.CAMERAS + "/"):
                worst = float("inf")
                step = _block_rows(int(x.attrs["height"]) * int(x.attrs["width"]) * 3)
                for r in range(0, x.shape[0], step):
                    fa, fb = _read_frames(x, r, r + step), _read_frames(y, r, r + step)
                    if fa.shape != fb.shape:
                        problems.append(f"{name}: frames {fb.shape}, source {fa.shape}")
                        break
                    worst = min(worst, _psnr(fa, fb))
                    if codec != "jpeg" and not np.array_equal(fa, fb):
                        bad = r + int(np.flatnonzero((fa != fb).reshape(len(fa), -1).any(1))[0])
                        problems.append(f"{name}: frame {bad} differs from the source")
                        break
                psnr[name.split("/", 1)[1]] = worst
            elif x.dtype.kind in "OSU" or h5py.check_string_dtype(x.dtype) or h5py.check_vlen_dtype(x.dtype):
                if _flat(x) != _flat(y):
                    problems.append(f"{name}: values differ from the source")
            elif not np.array_equal(x[()], y[()], equal_nan=x.dtype.kind == "f"):
                problems.append(f"{name}: values differ from the source")
        skip = {"codec", "jpeg_quality", "converted"}
        for k, v in a.attrs.items():
            if k not in skip and (
                k not in b.attrs or not np.array_equal(np.asarray(v), np.asarray(b.attrs[k]))
            ):
                problems.append(f"attribute {k!r} differs from the source")
    return {"ok": not problems, "problems": problems, "psnr": psnr}


def convert_dataset(
    src: str | Path,
    out: str | Path,
    codec: str,
    *,
    jpeg_quality: int = 95,
    chunk_frames: int | None = None,
    overwrite: bool = False,
    verify: bool = False,
    created_by: str = "",
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write ``out`` = ``src`` with cameras stored as ``codec``. Returns a summary dict."""
    src, out = Path(src), Path(out)
    check_codec(codec)
    if not 1 <= int(jpeg_quality) <= 100:
        raise ConfigError("--jpeg-quality", jpeg_quality, "must be in 1..100")
    if chunk_frames is not None and chunk_frames < 1:
        raise ConfigError("--chunk-frames", chunk_frames, "must be >= 1")
    if out.exists() and not overwrite:
        raise DatasetFormatError(out, "output exists (use --overwrite to replace it)")
    partial = out.with_name(out.name + ".partial")
    t0 = time.perf_counter()
    with GevrmFile(src) as ds:  # format and version checks, one-line errors for foreign files
        f = ds.f
        old_codec = str(ds.attrs.get("codec", ""))
        cf = chunk_frames or _source_chunk_frames(f)
        cams = list(f[S.CAMERAS].keys())
        n_frames = ds.n_frames
        bar = ensure(progress)
        bar.start(n_frames * len(cams) or None, f"convert {src.name} → {codec}")
        partial.unlink(missing_ok=True)
        try:
            with h5py.File(partial, "w") as g:

                def walk(sg: h5py.Group, dg: h5py.Group) -> None:
                    dg.attrs.update(dict(sg.attrs))
                    for name, obj in sg.items():
                        if isinstance(obj, h5py.Group):
                            walk(obj, dg.require_group(name))
                        elif sg.name == "/" + S.CAMERAS:
                            _copy_camera(obj, dg, name, codec, int(jpeg_quality), cf, bar)
                        else:
                            _copy_array(obj, dg, name, codec)

                walk(f, g)  # root attributes included
                g.attrs["codec"] = codec
                g.attrs["jpeg_quality"] = int(jpeg_quality)
                g.attrs["converted"] = json.dumps(
                    {
                        "from": str(src),
                        "from_codec": old_codec,
                        "by": created_by,
                        "at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                    }
                )
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    check = None
    if verify:
        check = verify_conversion(src, partial, codec)
        if not check["ok"]:
            partial.unlink(missing_ok=True)
            raise DatasetFormatError(out, f"verification failed: {check['problems'][0]}")
    os.replace(partial, out)
    with h5py.File(out, "r") as g:
        needs = sorted(plugin_filters(g))
    return {
        "src": str(src),
        "out": str(out),
        "from_codec": old_codec,
        "codec": codec,
        "chunk_frames": cf if codec not in ("jpeg", "png") else None,
        "cameras": cams,
        "frames": n_frames,
        "bytes_in": src.stat().st_size,
        "bytes_out": out.stat().st_size,
        "plugins_needed": needs,
        "verified": check,
        "seconds": time.perf_counter() - t0,
    }
