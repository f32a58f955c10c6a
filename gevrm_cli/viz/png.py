"""Static fallback: JPEG encoding for logging, and PNG strips and scatter plots drawn with OpenCV.

jpeg = encode_jpeg(frame)                         # RGB uint8 → JPEG bytes (for rr.EncodedImage)
write_png("goals.png", goal_strip(gen, ref))      # generated over ground truth, one column per frame
write_png("tsne.png", scatter(xy, colors))        # white canvas, one dot per point
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gevrm_cli.utils import atomic_path


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """One RGB uint8 (H, W, 3) frame → JPEG bytes (OpenCV wants BGR)."""
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {rgb.shape}")
    return buf.tobytes()


def colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] → (N, 3) uint8 RGB on the viridis map (time-within-trajectory colouring)."""
    import cv2

    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0)
    idx = (v * 255).round().astype(np.uint8).reshape(-1, 1)
    bgr = cv2.applyColorMap(idx, cv2.COLORMAP_VIRIDIS).reshape(-1, 3)
    return np.ascontiguousarray(bgr[:, ::-1])


def palette(n: int) -> np.ndarray:
    """``n`` distinct RGB uint8 colours (golden-ratio hues), stable for a given index."""
    import cv2

    hues = ((np.arange(n) * 0.618033988749895) % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 200, np.uint8), np.full(n, 230, np.uint8)], axis=1).reshape(-1, 1, 3)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(-1, 3)


def goal_strip(generated: np.ndarray, reference: np.ndarray, gap: int = 2) -> np.ndarray:
    """Generated frames above ground truth, one column per frame: (T, H, W, 3) ×2 → (2H+gap, T·W, 3)."""
    if generated.shape != reference.shape or generated.ndim != 4:
        raise ValueError(
            f"expected two (T, H, W, 3) arrays of one shape, got {generated.shape}, {reference.shape}"
        )
    t, h, w, _ = generated.shape
    top = generated.transpose(1, 0, 2, 3).reshape(h, t * w, 3)  # (H, T·W, 3)
    bottom = reference.transpose(1, 0, 2, 3).reshape(h, t * w, 3)
    sep = np.full((gap, t * w, 3), 255, np.uint8)
    return np.concatenate([top, sep, bottom], axis=0)


def stack_rows(rows: list[np.ndarray], gap: int = 6) -> np.ndarray:
    """Stack images of possibly different widths vertically on a white background."""
    if not rows:
        raise ValueError("nothing to stack")
    width = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        pad = np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)
        out += [np.concatenate([r, pad], axis=1), np.full((gap, width, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=0)


def scatter(
    xy: np.ndarray, colors: np.ndarray, size: int = 640, radius: int = 3, title: str = ""
) -> np.ndarray:
    """An RGB uint8 (size, size, 3) scatter plot of 2-D points, axis-scaled to fit with a margin."""
    import cv2

    img = np.full((size, size, 3), 255, np.uint8)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy):
        lo, hi = xy.min(0), xy.max(0)
        span = np.maximum(hi - lo, 1e-12)
        margin = 24
        pix = margin + (xy - lo) / span * (size - 2 * margin)
        pix[:, 1] = size - pix[:, 1]  # y up
        for (x, y), c in zip(pix.round().astype(int), np.asarray(colors, np.uint8)):
            cv2.circle(img, (int(x), int(y)), radius, tuple(int(v) for v in c), -1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (8, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def legend(
    entries: list[tuple[str, tuple[int, int, int]]], height: int, notes: tuple[str, ...] = ()
) -> np.ndarray:
    """A white (height, W, 3) panel: one coloured dot and name per entry, then free-text notes, so a
    figure says what its colours are. Entries that do not fit the height are counted in a last line."""
    import cv2

    line, width = 14, 240
    img = np.full((height, width, 3), 255, np.uint8)
    rows = max(1, (height - 8) // line - len(notes))
    shown = entries if len(entries) <= rows else entries[: rows - 1]
    y = 14
    for name, color in shown:
        cv2.circle(img, (10, y - 4), 4, tuple(int(v) for v in color), -1, cv2.LINE_AA)
        cv2.putText(img, name[:34], (20, y), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
        y += line
    if len(shown) < len(entries):
        cv2.putText(
            img, f"+{len(entries) - len(shown)} more", (20, y), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (0, 0, 0), 1
        )
        y += line
    for note in notes:
        cv2.putText(img, note[:40], (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.34, (60, 60, 60), 1, cv2.LINE_AA)
        y += line
    return img


def side_by_side(images: list[np.ndarray], gap: int = 8) -> np.ndarray:
    """Concatenate equally tall RGB images horizontally with white gaps."""
    h = max(i.shape[0] for i in images)
    parts = []
    for im in images:
        pad = np.full((h - im.shape[0], im.shape[1], 3), 255, np.uint8)
        parts += [np.concatenate([im, pad], axis=0), np.full((h, gap, 3), 255, np.uint8)]
    return np.concatenate(parts[:-1], axis=1)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG, atomically."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise OSError(f"{path}: could not write PNG")
    return path


__all__ = [
    "colormap",
    "encode_jpeg",
    "goal_strip",
    "legend",
    "palette",
    "scatter",
    "side_by_side",
    "stack_rows",
    "write_png",
]
