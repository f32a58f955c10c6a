"""FVD feature extractors, the two published FVD protocols, and the clip policy.

FVD is one network (the tf.hub ``deepmind/i3d-kinetics-400/1`` I3D, 400-d Kinetics logits averaged
over time) run under different protocols by the people who publish its weight files. gevrm
reproduces each publisher's preprocessing, network constants and statistics, chosen with
``--fvd-protocol`` (default: the protocol of the weight file found):

================  =============================================  ===========================================
protocol          ``stylegan-v`` (``i3d_torchscript.pt``)        ``videogpt`` (``i3d_pretrained_400.pt``)
================  =============================================  ===========================================
network           TorchScript port of the tf.hub graph; with     ``InceptionI3d`` as VideoGPT publishes it
                  the piergiaj-layout file: BatchNorm eps 1e-3   with that file: BatchNorm eps 1e-5
                  (Sonnet's, the graph's own)
frames            each frame squashed to 224×224 (bilinear,      shorter side to 224 (bilinear,
                  align_corners=False), x/255·2 − 1              align_corners=False, other side
                                                                 ceil(side·scale)), centre crop 224×224
                                                                 at ((side − 224) // 2), (x/255 − 0.5)·2
covariance        biased (1/N), StyleGAN-V's ``FeatureStats``    unbiased (N − 1), VideoGPT's ``cov``
================  =============================================  ===========================================

The ``videogpt`` frames are VideoGPT's ``data.preprocess`` (resize, crop, −0.5) followed by the ×2
that common_metrics_on_video_quality's ``fvd/videogpt`` and TATS apply to reach the [−1, 1] range the
network was converted for (VideoGPT's own FVD script feeds the [−0.5, 0.5] output unscaled). The
Fréchet distance itself is the same eigh-based float64 computation for both (frechet.py); VideoGPT's
float32 SVD square root differs from it only by round-off.

Both protocols take one 16-frame clip per video (the first 16 evaluated frames, as StyleGAN-V does
for generated videos; the paired reference uses the same frames), uint8 input.

Two detectors give that feature:

* ``TorchScriptI3D``: StyleGAN-V's published ``i3d_torchscript.pt`` (a TorchScript port of tf.hub
  ``deepmind/i3d-kinetics-400/1``), loaded with ``torch.jit.load`` on CPU and called exactly like
  StyleGAN-V: ``detector(uint8 B×C×T×H×W, rescale=True, resize=True, return_features=True)``. Its
  constants are baked in, so it serves the ``stylegan-v`` protocol only.
* ``I3D``: our module, whose state dict follows piergiaj/pytorch-i3d's ``InceptionI3d`` key layout
  (``Conv3d_1a_7x7.conv3d.weight``, ``Mixed_3b.b1b.bn.running_mean``, …, ``logits.conv3d.{weight,bias}``),
  so VideoGPT/DIGAN's ``i3d_pretrained_400.pt`` (converted from the same tf.hub model) loads
  strictly. ``I3DConfig.bn_eps`` is the protocol's BatchNorm eps; preprocessing runs outside the
  network (``preprocess_squash`` / ``preprocess_center_crop``). ``width`` < 1 builds a narrower
  copy for tests.

Clips shorter than 16 frames: ``short_clips="error"`` (default) refuses; ``"pad"`` repeats the last
frame up to 16 (and the result says so). Our I3D needs ≥ 9 frames in any case (temporal stride 8
then a 2-frame average pool).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from gevrm_cli.errors import DatasetFormatError

FVD_FRAMES = 16
FVD_SIZE = 224
FVD_DIM = 400
SHORT_CLIP_POLICIES = ("error", "pad")


@dataclass(frozen=True)
class FVDProtocol:
    """How one publisher runs the I3D: network constant, frame preprocessing, covariance."""

    name: str
    bn_eps: float
    """BatchNorm eps of our I3D under this protocol."""
    frames: str
    """"squash" (resize to 224×224) or "center-crop" (shorter side to 224, centre crop)."""
    unbiased: bool
    """Covariance normalisation in the Fréchet distance: N − 1 (True) or N."""
    weight_file: str
    """The weight file published with the protocol (its default when that file is found)."""
    reference: str
    """Where the protocol comes from (recorded in the result)."""


FVD_PROTOCOLS = {
    "stylegan-v": FVDProtocol(
        "stylegan-v",
        bn_eps=1e-3,
        frames="squash",
        unbiased=False,
        weight_file="i3d_torchscript.pt",
        reference="StyleGAN-V src/metrics/frechet_video_distance.py (i3d_torchscript.pt, rescale+resize, "
        "biased covariance)",
    ),
    "videogpt": FVDProtocol(
        "videogpt",
        bn_eps=1e-5,
        frames="center-crop",
        unbiased=True,
        weight_file="i3d_pretrained_400.pt",
        reference="VideoGPT fvd/pytorch_i3d.py InceptionI3d (BatchNorm eps 1e-5) + data.preprocess centre crop, "
        "[-1, 1] as common_metrics fvd/videogpt; unbiased covariance",
    ),
}
FVD_PROTOCOL_NAMES = tuple(FVD_PROTOCOLS)


def protocol_for_file(filename: str) -> FVDProtocol:
    """The protocol published with a detector weight file."""
    for p in FVD_PROTOCOLS.values():
        if p.weight_file == filename:
            return p
    raise ValueError(f"no FVD protocol is published with {filename}")


def preprocess_squash(videos: torch.Tensor) -> torch.Tensor:
    """StyleGAN-V frames: uint8 (B, T, H, W, 3) → each frame bilinear to 224×224, x/255·2 − 1; (B, 3, T, 224, 224)."""
    b, t, h, w, _ = videos.shape
    x = videos.permute(0, 1, 4, 2, 3).reshape(b * t, 3, h, w).float()  # (B·T, 3, H, W)
    if (h, w) != (FVD_SIZE, FVD_SIZE):
        x = F.interpolate(x, size=(FVD_SIZE, FVD_SIZE), mode="bilinear", align_corners=False)
    x = x / 255.0 * 2.0 - 1.0
    return x.reshape(b, t, 3, FVD_SIZE, FVD_SIZE).permute(0, 2, 1, 3, 4)


def center_crop_size(h: int, w: int, size: int = FVD_SIZE) -> tuple[int, int]:
    """VideoGPT's resize target: the shorter side to ``size``, the other ``ceil(side · size / shorter)``."""
    scale = size / min(h, w)
    return (size, math.ceil(w * scale)) if h < w else (math.ceil(h * scale), size)


def preprocess_center_crop(videos: torch.Tensor) -> torch.Tensor:
    """VideoGPT frames: uint8 (B, T, H, W, 3) → /255, shorter side to 224, centre crop, (x − 0.5)·2; (B, 3, T, 224, 224)."""
    b, t, h, w, _ = videos.shape
    x = videos.permute(0, 1, 4, 2, 3).reshape(b * t, 3, h, w).float() / 255.0  # same op order as VideoGPT
    x = F.interpolate(x, size=center_crop_size(h, w), mode="bilinear", align_corners=False)
    hh, ww = x.shape[2:]
    top, left = (hh - FVD_SIZE) // 2, (ww - FVD_SIZE) // 2
    x = x[:, :, top : top + FVD_SIZE, left : left + FVD_SIZE]
    x = (x - 0.5) * 2.0
    return x.reshape(b, t, 3, FVD_SIZE, FVD_SIZE).permute(0, 2, 1, 3, 4)


PREPROCESS = {"squash": preprocess_squash, "center-crop": preprocess_center_crop}


def select_clip(
    videos: torch.Tensor, num_frames: int = FVD_FRAMES, short_clips: str = "error"
) -> torch.Tensor:
    """(B, T, H, W, 3) → (B, num_frames, H, W, 3): the first ``num_frames``, or padded per the policy."""
    t = videos.shape[1]
    if t >= num_frames:
        return videos[:, :num_frames]
    if short_clips == "pad":
        # Documented deviation for short goal videos: repeat the last frame (never silently: the
        # result records fvd.padded_frames).
        pad = videos[:, -1:].expand(-1, num_frames - t, -1, -1, -1)
        return torch.cat([videos, pad], dim=1)
    raise ValueError(
        f"FVD needs {num_frames}-frame clips (StyleGAN-V protocol) but the videos have {t} evaluated frames; "
        "use --include-cond-frames or --short-clips pad (repeats the last frame, recorded in the output)"
    )


# ---------------------------------------------------------------- our I3D (piergiaj key layout)


def _same_pad(size: int, k: int, s: int) -> tuple[int, int]:
    # TF "SAME" padding: total = max(k − s, 0) if size % s == 0 else max(k − size % s, 0), front = total // 2.
    total = max(k - s, 0) if size % s == 0 else max(k - size % s, 0)
    return total // 2, total - total // 2


def _pad_same(x: torch.Tensor, kernel: tuple[int, int, int], stride: tuple[int, int, int]) -> torch.Tensor:
    t, h, w = x.shape[2:]
    pt, ph, pw = (_same_pad(n, k, s) for n, k, s in zip((t, h, w), kernel, stride))
    return F.pad(x, (*pw, *ph, *pt))


class Unit3D(nn.Module):
    """Conv3d (TF SAME padding) → BatchNorm3d(eps, default 0.001) → ReLU; keys ``conv3d.*``, ``bn.*``."""

    def __init__(
        self,
        cin: int,
        cout: int,
        kernel: tuple[int, int, int] = (1, 1, 1),
        stride: tuple[int, int, int] = (1, 1, 1),
        bn: bool = True,
        bias: bool = False,
        relu: bool = True,
        eps: float = 1e-3,
    ) -> None:
        super().__init__()
        self.kernel, self.stride, self.relu = kernel, stride, relu
        self.conv3d = nn.Conv3d(cin, cout, kernel_size=kernel, stride=stride, padding=0, bias=bias)
        if bn:
            self.bn = nn.BatchNorm3d(cout, eps=eps, momentum=0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv3d(_pad_same(x, self.kernel, self.stride))
        if hasattr(self, "bn"):
            x = self.bn(x)
        return F.relu(x) if self.relu else x


class MaxPool3dSame(nn.Module):
    def __init__(self, kernel: tuple[int, int, int], stride: tuple[int, int, int]) -> None:
        super().__init__()
        self.kernel, self.stride = kernel, stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Zero padding as in piergiaj's port; inputs are post-ReLU (≥ 0) so it equals TF's −inf padding.
        return F.max_pool3d(_pad_same(x, self.kernel, self.stride), self.kernel, self.stride)


class InceptionModule(nn.Module):
    """Branches b0 (1×1), b1a→b1b (1×1→3×3×3), b2a→b2b (1×1→3×3×3), b3a→b3b (max pool→1×1)."""

    def __init__(self, cin: int, c: tuple[int, int, int, int, int, int], eps: float = 1e-3) -> None:
        super().__init__()
        self.b0 = Unit3D(cin, c[0], eps=eps)
        self.b1a = Unit3D(cin, c[1], eps=eps)
        self.b1b = Unit3D(c[1], c[2], (3, 3, 3), eps=eps)
        self.b2a = Unit3D(cin, c[3], eps=eps)
        self.b2b = Unit3D(c[3], c[4], (3, 3, 3), eps=eps)
        self.b3a = MaxPool3dSame((3, 3, 3), (1, 1, 1))
        self.b3b = Unit3D(cin, c[5], eps=eps)
        self.out_channels = c[0] + c[2] + c[4] + c[5]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [self.b0(x), self.b1b(self.b1a(x)), self.b2b(self.b2a(x)), self.b3b(self.b3a(x))], dim=1
        )


# Inception-v1 I3D channel table (Carreira & Zisserman 2017; piergiaj's InceptionI3d).
_MIXED = {
    "Mixed_3b": (64, 96, 128, 16, 32, 32),
    "Mixed_3c": (128, 128, 192, 32, 96, 64),
    "Mixed_4b": (192, 96, 208, 16, 48, 64),
    "Mixed_4c": (160, 112, 224, 24, 64, 64),
    "Mixed_4d": (128, 128, 256, 24, 64, 64),
    "Mixed_4e": (112, 144, 288, 32, 64, 64),
    "Mixed_4f": (256, 160, 320, 32, 128, 128),
    "Mixed_5b": (256, 160, 320, 32, 128, 128),
    "Mixed_5c": (384, 192, 384, 48, 128, 128),
}


@dataclass(frozen=True)
class I3DConfig:
    """Architecture of our I3D."""

    width: float = 1.0
    """Channel multiplier; 1.0 is the published network (only 1.0 loads published weights)."""
    num_classes: int = FVD_DIM
    """Logit size; Kinetics-400 → 400 (the FVD feature)."""
    bn_eps: float = 1e-3
    """BatchNorm eps: 1e-3 (the tf.hub graph, piergiaj; ``stylegan-v``) or 1e-5 (VideoGPT; ``videogpt``)."""

    def __post_init__(self) -> None:
        if not 0 < self.bn_eps < 1:
            raise ValueError(f"I3DConfig.bn_eps={self.bn_eps}: must be in (0, 1)")
        if not 0 < self.width <= 1:
            raise ValueError(f"I3DConfig.width={self.width}: must be in (0, 1]")
        if self.num_classes < 1:
            raise ValueError(f"I3DConfig.num_classes={self.num_classes}: must be ≥ 1")


class I3D(nn.Module):
    """InceptionI3d; ``forward`` takes (B, 3, T, 224, 224) in [−1, 1], returns (B, num_classes) logits averaged over time."""

    def __init__(self, cfg: I3DConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or I3DConfig()

        def ch(n: int) -> int:
            return max(1, round(n * cfg.width))

        eps = cfg.bn_eps
        self.Conv3d_1a_7x7 = Unit3D(3, ch(64), (7, 7, 7), (2, 2, 2), eps=eps)
        self.MaxPool3d_2a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        self.Conv3d_2b_1x1 = Unit3D(ch(64), ch(64), eps=eps)
        self.Conv3d_2c_3x3 = Unit3D(ch(64), ch(192), (3, 3, 3), eps=eps)
        self.MaxPool3d_3a_3x3 = MaxPool3dSame((1, 3, 3), (1, 2, 2))
        cin = ch(192)
        for name, c in _MIXED.items():
            if name == "Mixed_4b":
                self.MaxPool3d_4a_3x3 = MaxPool3dSame((3, 3, 3), (2, 2, 2))
            if name == "Mixed_5b":
                self.MaxPool3d_5a_2x2 = MaxPool3dSame((2, 2, 2), (2, 2, 2))
            mod = InceptionModule(cin, tuple(ch(v) for v in c), eps=eps)
            setattr(self, name, mod)
            cin = mod.out_channels
        self.logits = Unit3D(cin, cfg.num_classes, bn=False, bias=True, relu=False)
        self._order = [
            "Conv3d_1a_7x7",
            "MaxPool3d_2a_3x3",
            "Conv3d_2b_1x1",
            "Conv3d_2c_3x3",
            "MaxPool3d_3a_3x3",
            "Mixed_3b",
            "Mixed_3c",
            "MaxPool3d_4a_3x3",
            "Mixed_4b",
            "Mixed_4c",
            "Mixed_4d",
            "Mixed_4e",
            "Mixed_4f",
            "MaxPool3d_5a_2x2",
            "Mixed_5b",
            "Mixed_5c",
        ]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for name in self._order:
            x = getattr(self, name)(x)  # ends at (B, 1024, T/8, 7, 7)
        if x.shape[2] < 2 or x.shape[3] < 7 or x.shape[4] < 7:
            raise ValueError(
                f"I3D: input too small for the [2, 7, 7] average pool (features {tuple(x.shape[2:])})"
            )
        x = F.avg_pool3d(x, kernel_size=(2, 7, 7), stride=1)  # (B, 1024, T', 1, 1)
        x = self.logits(x)  # dropout is identity in eval; (B, classes, T', 1, 1)
        return x.squeeze(4).squeeze(3).mean(dim=2)  # logits averaged over time (VideoGPT's FVD feature)


def random_i3d(seed: int = 0, width: float = 1.0, bn_eps: float = 1e-3) -> I3D:
    """Random He-normal weights (tests/benchmarks only)."""
    g = torch.Generator().manual_seed(seed)
    m = I3D(I3DConfig(width=width, bn_eps=bn_eps))
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.Conv3d):
                mod.weight.copy_(
                    torch.randn(mod.weight.shape, generator=g) * (2.0 / mod.weight[0].numel()) ** 0.5
                )
                if mod.bias is not None:
                    mod.bias.zero_()
    return m.eval()


# ---------------------------------------------------------------- detectors: uint8 videos → 400-d


class OwnI3DDetector:
    """Our I3D with one protocol's preprocessing. ``__call__`` on uint8 (B, T, H, W, 3) → (B, 400) float32."""

    def __init__(self, model: I3D, device: str | torch.device = "cpu", frames: str = "squash") -> None:
        if frames not in PREPROCESS:
            raise ValueError(f"frames={frames!r}: must be one of {tuple(PREPROCESS)}")
        self.model = model.eval().to(device)
        self.device = torch.device(device)
        self.frames = frames
        crop = (
            "bilinear resize to 224×224, x/255*2-1"
            if frames == "squash"
            else "shorter side bilinear to 224, centre crop 224×224, (x/255-0.5)*2"
        )
        self.implementation = f"gevrm I3D (piergiaj layout, BatchNorm eps {model.cfg.bn_eps:g}), {crop}"

    @torch.inference_mode()
    def __call__(self, videos: torch.Tensor) -> torch.Tensor:
        x = PREPROCESS[self.frames](videos.to(self.device))  # (B, 3, T, 224, 224)
        return self.model(x).float().cpu()


class TorchScriptI3D:
    """StyleGAN-V's ``i3d_torchscript.pt``, called as StyleGAN-V calls it (uint8, rescale and resize inside)."""

    implementation = "StyleGAN-V i3d_torchscript.pt (rescale=True, resize=True, return_features=True)"

    def __init__(self, path: str | Path, device: str | torch.device = "cpu") -> None:
        try:
            # TorchScript archives hold code + tensors, not arbitrary pickles; map to CPU first.
            # The published detector only exists as TorchScript, so torch's deprecation notice is moot.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                self.model = torch.jit.load(str(path), map_location="cpu").eval().to(device)
        except Exception as e:
            raise DatasetFormatError(
                path, f"cannot be loaded as TorchScript ({type(e).__name__}: {e})"
            ) from e
        self.device = torch.device(device)

    @torch.inference_mode()
    def __call__(self, videos: torch.Tensor) -> torch.Tensor:
        x = videos.to(self.device).permute(0, 4, 1, 2, 3).contiguous()  # (B, 3, T, H, W) uint8
        feats = self.model(x, rescale=True, resize=True, return_features=True)
        return feats.float().reshape(videos.shape[0], -1).cpu()
