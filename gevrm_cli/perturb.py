"""The five image perturbations of the GEVRM paper's perturbed-CALVIN evaluation (Appendix A.1).

GEVRM paper, "Environment perturbations Details":
1. shift: random translation towards the upper left, at most 0.1 of the image size;
2. rotation: random counter-clockwise rotation, at most 30 degrees;
3. color: saturation, brightness, contrast and sharpness jittered with a random factor of at most 3;
4. occlusion: 1-3 occluding blocks with sides up to 60 px (at 200 px; scaled with the resolution);
5. noise: random noise blocks.

Choices the paper leaves open (deliberate, documented): uncovered borders after a warp are black; the
colour factors are drawn log-uniformly in [1/3, 3] (1 = unchanged; "max factor 3" both ways) and
applied in the order brightness, contrast, saturation, sharpness with PIL ``ImageEnhance`` semantics;
occluders are black rectangles with sides uniform in [15, 60] px; noise blocks are 1-3 rectangles with
sides in [15, 60] px filled with uniform random pixels.

`Perturber` keeps the parameters fixed between resamples: once per subtask (default for shift,
rotation, color and occlusion), per episode, or per step (default for noise). The evaluation calls
``reset("episode")`` at a chain start and ``reset("subtask")`` before every subtask.

Severity levels (beyond the paper, ImageNet-C style): ``severity="paper"`` (the default) draws the
paper's random magnitudes above, unchanged; levels 1-5 fix the magnitude (`SEVERITY_LEVELS`; only the
parts that do not change the strength stay random: block positions, noise pixels, whether a colour
factor brightens or darkens). The paper's setting draws uniformly up to level 4 (`PAPER_LEVEL`):

| level | shift (up-left, both axes) | rotation (CCW) | color (each factor f or 1/f) | occlusion / noise blocks |
|---|---|---|---|---|
| 1 | 0.025 of the image | 5° | 1.25 | 1 block, side 30 px |
| 2 | 0.05 | 10° | 1.5 | 2 blocks, side 40 px |
| 3 | 0.075 | 20° | 2 | 3 blocks, side 50 px |
| 4 | 0.1 (paper's maximum) | 30° (paper's maximum) | 3 (paper's maximum) | 3 blocks, side 60 px (paper's maximum) |
| 5 | 0.15 | 45° | 4 | 4 blocks, side 70 px |
| paper | U(0, 0.1) per axis | U(0°, 30°) | log-U(1/3, 3) per factor | 1-3 blocks, sides U(15, 60) px |

Block sides are at 200 px and scale with the image like the paper's.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

PERTURBATIONS = ("shift", "rotation", "color", "occlusion", "noise")
RESAMPLE = ("subtask", "episode", "step")
DEFAULT_RESAMPLE = {
    "shift": "subtask",
    "rotation": "subtask",
    "color": "subtask",
    "occlusion": "subtask",
    "noise": "step",
}
MAX_SHIFT = 0.1
MAX_ROTATION = 30.0
MAX_COLOR_FACTOR = 3.0
BLOCK_SIDE = (15, 60)  # px at 200 px
REFERENCE_SIZE = 200
PAPER = "paper"
SEVERITIES = (1, 2, 3, 4, 5)
PAPER_LEVEL = 4  # the paper's draws are uniform up to this level's magnitude
# Per kind, the fixed magnitude of levels 1-5 (the table in the module docstring).
SEVERITY_LEVELS: dict[str, tuple[Any, ...]] = {
    "shift": (0.025, 0.05, 0.075, 0.1, 0.15),  # fraction of the image size, both axes
    "rotation": (5.0, 10.0, 20.0, 30.0, 45.0),  # degrees counter-clockwise
    "color": (1.25, 1.5, 2.0, 3.0, 4.0),  # every enhancement factor is f or 1/f
    "occlusion": ((1, 30), (2, 40), (3, 50), (3, 60), (4, 70)),  # (blocks, side px at 200 px)
    "noise": ((1, 30), (2, 40), (3, 50), (3, 60), (4, 70)),
}


def _check_kind(kind: str) -> None:
    if kind not in PERTURBATIONS:
        raise ValueError(f"perturbation {kind!r}: expected one of {', '.join(PERTURBATIONS)}")


def check_severity(severity: int | str) -> int | str:
    """``severity`` as ``"paper"`` or an int in 1..5 (strings "1".."5" accepted); ValueError otherwise."""
    if isinstance(severity, str) and severity.strip().lower() == PAPER:
        return PAPER
    try:
        level = int(severity)
    except (TypeError, ValueError):
        level = -1
    if level not in SEVERITIES or (isinstance(severity, float) and severity != level):
        raise ValueError(f"severity {severity!r}: expected paper or one of 1-5")
    return level


def _blocks(
    rng: np.random.Generator, h: int, w: int, fixed: tuple[int, int] | None = None
) -> list[tuple[int, int, int, int]]:
    scale = min(h, w) / REFERENCE_SIZE
    if fixed is not None:  # a severity level: fixed count and side, random positions
        count, side = fixed
        lo = hi = max(1, round(side * scale))
    else:
        count = None
        lo, hi = max(1, round(BLOCK_SIDE[0] * scale)), max(1, round(BLOCK_SIDE[1] * scale))
    out = []
    for _ in range(int(rng.integers(1, 4)) if count is None else count):
        bh, bw = (int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))) if fixed is None else (lo, lo)
        bh, bw = min(bh, h), min(bw, w)
        y, x = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
        out.append((y, x, bh, bw))
    return out


def sample_params(
    kind: str, rng: np.random.Generator, size: tuple[int, int], severity: int | str = PAPER
) -> dict[str, Any]:
    """Draw the parameters of one perturbation for images of ``size = (H, W)`` at ``severity``."""
    _check_kind(kind)
    severity = check_severity(severity)
    h, w = size
    if severity != PAPER:
        return _level_params(kind, rng, h, w, SEVERITY_LEVELS[kind][severity - 1])
    if kind == "shift":
        return {"dx": float(rng.uniform(0, MAX_SHIFT)), "dy": float(rng.uniform(0, MAX_SHIFT))}
    if kind == "rotation":
        return {"angle": float(rng.uniform(0, MAX_ROTATION))}
    if kind == "color":
        f = np.exp(rng.uniform(-np.log(MAX_COLOR_FACTOR), np.log(MAX_COLOR_FACTOR), size=4))
        return dict(zip(("brightness", "contrast", "saturation", "sharpness"), map(float, f)))
    if kind == "occlusion":
        return {"blocks": _blocks(rng, h, w)}
    blocks = _blocks(rng, h, w)
    noise = [rng.integers(0, 256, size=(bh, bw, 3), dtype=np.uint8) for (_, _, bh, bw) in blocks]
    return {"blocks": blocks, "noise": noise}


def _level_params(kind: str, rng: np.random.Generator, h: int, w: int, level: Any) -> dict[str, Any]:
    if kind == "shift":
        return {"dx": float(level), "dy": float(level)}
    if kind == "rotation":
        return {"angle": float(level)}
    if kind == "color":
        signs = rng.choice([-1.0, 1.0], size=4)
        return dict(zip(("brightness", "contrast", "saturation", "sharpness"), map(float, level**signs)))
    blocks = _blocks(rng, h, w, fixed=level)
    if kind == "occlusion":
        return {"blocks": blocks}
    noise = [rng.integers(0, 256, size=(bh, bw, 3), dtype=np.uint8) for (_, _, bh, bw) in blocks]
    return {"blocks": blocks, "noise": noise}


def _gray(img: np.ndarray) -> np.ndarray:
    # PIL "L" conversion (ITU-R 601-2 luma)
    return img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114


def _color(img: np.ndarray, p: dict[str, float]) -> np.ndarray:
    x = img.astype(np.float32)
    x = np.clip(x * p["brightness"], 0, 255)
    mean = float(np.round(_gray(x).mean()))
    x = np.clip(mean + p["contrast"] * (x - mean), 0, 255)
    g = _gray(x)[..., None]
    x = np.clip(g + p["saturation"] * (x - g), 0, 255)
    # PIL ImageFilter.SMOOTH kernel; PIL keeps the 1-px border unfiltered
    k = np.array([[1, 1, 1], [1, 5, 1], [1, 1, 1]], np.float32) / 13.0
    smooth = cv2.filter2D(x, -1, k, borderType=cv2.BORDER_REPLICATE)
    smooth[0, :], smooth[-1, :], smooth[:, 0], smooth[:, -1] = x[0, :], x[-1, :], x[:, 0], x[:, -1]
    x = np.clip(smooth + p["sharpness"] * (x - smooth), 0, 255)
    return np.round(x).astype(np.uint8)


def _apply_hwc(img: np.ndarray, kind: str, p: dict[str, Any]) -> np.ndarray:
    h, w = img.shape[:2]
    if kind == "shift":
        m = np.float32([[1, 0, -p["dx"] * w], [0, 1, -p["dy"] * h]])  # content moves up and left
        return cv2.warpAffine(
            img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
    if kind == "rotation":
        m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), p["angle"], 1.0)  # cv2: positive = CCW
        return cv2.warpAffine(
            img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
    if kind == "color":
        return _color(img, p)
    out = img.copy()
    for i, (y, x, bh, bw) in enumerate(p["blocks"]):
        bh, bw = min(bh, h - y), min(bw, w - x)
        if bh <= 0 or bw <= 0:
            continue
        out[y : y + bh, x : x + bw] = 0 if kind == "occlusion" else p["noise"][i][:bh, :bw]
    return out


def _layout(shape: tuple[int, ...]) -> str:
    if len(shape) >= 3 and shape[-1] == 3:
        return "hwc"
    if len(shape) >= 3 and shape[-3] == 3:
        return "chw"
    raise ValueError(f"image of shape {shape}: expected (..., H, W, 3) or (..., 3, H, W)")


def _image_size(img: Any) -> tuple[int, int]:
    shape = tuple(img.shape)
    return (shape[-3], shape[-2]) if _layout(shape) == "hwc" else (shape[-2], shape[-1])


def apply_params(img: Any, kind: str, params: dict[str, Any]) -> Any:
    """Apply one perturbation with fixed ``params`` to a uint8 image or batch (numpy or torch).

    Accepts HWC, CHW and any leading batch dimensions; every image of a batch gets the same params.
    Returns the same type, dtype, layout and device as the input.
    """
    _check_kind(kind)
    is_torch = type(img).__module__.startswith("torch")
    arr = img.detach().cpu().numpy() if is_torch else np.asarray(img)
    if arr.dtype != np.uint8:
        raise TypeError(f"perturbations take uint8 images, got {arr.dtype}")
    layout = _layout(arr.shape)
    hwc = arr if layout == "hwc" else np.moveaxis(arr, -3, -1)
    lead = hwc.shape[:-3]
    flat = np.ascontiguousarray(hwc).reshape(-1, *hwc.shape[-3:])  # (N, H, W, 3)
    out = np.stack([_apply_hwc(np.ascontiguousarray(x), kind, params) for x in flat]).reshape(
        *lead, *hwc.shape[-3:]
    )
    if layout == "chw":
        out = np.moveaxis(out, -1, -3)
    out = np.ascontiguousarray(out)
    if is_torch:
        import torch

        return torch.from_numpy(out).to(img.device)
    return out


def apply_perturbation(
    img: Any, kind: str, rng: np.random.Generator, severity: int | str = PAPER, **params: Any
) -> Any:
    """Draw params for ``kind`` from ``rng`` (any given in ``params`` override the draw) and apply them."""
    drawn = sample_params(kind, rng, _image_size(img), severity)
    drawn.update(params)
    return apply_params(img, kind, drawn)


class Perturber:
    """A seeded perturbation whose parameters are resampled per subtask, per episode or per step.

    Args:
        kind: one of `PERTURBATIONS`.
        seed: seeds the parameter stream; the same seed and call sequence give the same images.
        resample: "subtask", "episode" or "step"; None takes `DEFAULT_RESAMPLE[kind]`.
        severity: "paper" (the paper's random magnitudes) or a level 1-5 (`SEVERITY_LEVELS`).
    """

    def __init__(
        self, kind: str, seed: int = 0, resample: str | None = None, severity: int | str = PAPER
    ) -> None:
        _check_kind(kind)
        self.severity = check_severity(severity)
        resample = resample or DEFAULT_RESAMPLE[kind]
        if resample not in RESAMPLE:
            raise ValueError(f"resample={resample!r}: expected one of {', '.join(RESAMPLE)}")
        self.kind, self.seed, self.resample = kind, seed, resample
        self.rng = np.random.default_rng(seed)
        # one draw per image size, so a static and a wrist camera perturbed by the same Perturber each
        # keep their parameters for the whole subtask
        self.params: dict[tuple[int, int], dict[str, Any]] = {}

    def reset(self, scope: str = "subtask", seed: int | None = None) -> None:
        """Mark a boundary: ``scope`` is "subtask" or "episode"; ``seed`` restarts the stream.

        "episode" resamples under every policy; "subtask" resamples unless resample="episode".
        """
        if scope not in ("subtask", "episode"):
            raise ValueError(f"scope={scope!r}: expected 'subtask' or 'episode'")
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if scope == "episode" or self.resample != "episode":
            self.params = {}

    def __call__(self, img: Any) -> Any:
        size = _image_size(img)
        if size not in self.params or self.resample == "step":
            self.params[size] = sample_params(self.kind, self.rng, size, self.severity)
        return apply_params(img, self.kind, self.params[size])
