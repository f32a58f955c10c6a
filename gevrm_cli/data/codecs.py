"""Image codecs and HDF5 filter options. Every codec decodes to the same uint8 (T, H, W, 3)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from gevrm_cli.data.schema import CODECS
from gevrm_cli.errors import ConfigError

try:  # registers Blosc/Zstd filters; needed in every process that reads such files
    import hdf5plugin
except ImportError:  # pragma: no cover - hdf5plugin is a dependency, but keep gzip usable without it
    hdf5plugin = None


def check_codec(codec: str) -> str:
    if codec not in CODECS:
        raise ConfigError("--codec", codec, f"must be one of {', '.join(CODECS)}")
    if codec in ("zstd", "lz4") and hdf5plugin is None:
        raise ConfigError("--codec", codec, "needs hdf5plugin (pip install hdf5plugin), or use gzip/lzf")
    return codec


def filter_kwargs(codec: str) -> dict[str, Any]:
    """h5py create_dataset keyword arguments for a lossless filter."""
    if codec == "none":
        return {}
    if codec == "gzip":
        return {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    if codec == "lzf":
        return {"compression": "lzf", "shuffle": True}
    if codec == "zstd":
        return dict(hdf5plugin.Blosc(cname="zstd", clevel=3, shuffle=hdf5plugin.Blosc.SHUFFLE))
    if codec == "lz4":
        return dict(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE))
    raise ConfigError("codec", codec, "not a lossless HDF5 filter")


def lowdim_codec(image_codec: str) -> str:
    """Low-dim arrays are always stored losslessly; pick the filter matching the image choice."""
    if image_codec in ("jpeg", "png"):
        return "zstd" if hdf5plugin is not None else "gzip"
    return image_codec


def encode_image(img: np.ndarray, codec: str, quality: int = 95) -> np.ndarray:
    """RGB uint8 (H, W, 3) → encoded bytes as a 1-D uint8 array."""
    bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif codec == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise ConfigError("codec", codec, "not an image codec")
    if not ok:
        raise ValueError("image encoding failed")
    return buf.reshape(-1)


def encode_frames(frames: np.ndarray, codec: str, quality: int = 95) -> list[np.ndarray]:
    return [encode_image(f, codec, quality) for f in frames]


# OpenCV >= 4.10 decodes straight to RGB: one pass less than BGR + cvtColor, same pixels.
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def imdecode_rgb(buf: np.ndarray) -> np.ndarray | None:
    """Encoded image bytes → RGB uint8 (H, W, 3), or None if OpenCV cannot decode them."""
    data = np.asarray(buf, dtype=np.uint8)
    if _IMREAD_RGB is not None:
        return cv2.imdecode(data, _IMREAD_RGB)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_image(buf: np.ndarray) -> np.ndarray:
    img = imdecode_rgb(buf)
    if img is None:
        raise ValueError("corrupt image bytes")
    return img


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """(T, H, W, 3) uint8 → (T, h, w, 3). INTER_AREA when shrinking (no aliasing), linear when growing."""
    if size is None:
        return frames
    h, w = size
    if frames.shape[1:3] == (h, w):
        return frames
    interp = cv2.INTER_AREA if (h < frames.shape[1] or w < frames.shape[2]) else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])


def split_channels(frames: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """(T, H, W, C) uint8 → a fresh (T, C, h, w) array, resized to ``size`` (as :func:`resize_frames`).

    The HWC → CHW reorder is one ``cv2.split`` over the whole window: each output plane
    ``out[:, c]`` viewed as (T, h*w) is a strided 2-D matrix OpenCV writes into directly, at about
    memcpy speed, where numpy's transpose copy of the same bytes costs ~10x a memcpy."""
    frames = resize_frames(frames, size)
    t, h, w, c = frames.shape
    out = np.empty((t, c, h, w), np.uint8)
    if t == 0 or h * w == 0:
        return out
    if c == 1:
        out[:, 0] = frames[..., 0]
        return out
    planes = [out[:, k].reshape(t, h * w) for k in range(c)]
    got = cv2.split(np.ascontiguousarray(frames).reshape(t, h * w, c), planes)
    # OpenCV reallocates instead of writing in place when it dislikes a destination: copy then.
    for k, g in enumerate(got):
        if not np.may_share_memory(g, out):
            out[:, k] = g.reshape(t, h, w)
    return out
