"""ResNet-34 image encoder, the "resnetv1-34-bridge" variant used by GEVRM's goal-guided policy.

What differs from torchvision's ``resnet34`` (docs/bridge_policy.md §2.1):
- GroupNorm (4 groups, eps 1e-5) instead of BatchNorm, so the encoder behaves the same at batch 1
  (closed-loop control) as in training;
- swish activations; optional row/column coordinate channels appended to the input;
- global average pooling to ``widths[-1]`` features (512 for ResNet-34) and no ``fc`` head.

Module and parameter names follow torchvision (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0``...), so ImageNet weights saved from torchvision can be loaded from a local
file with :func:`load_torchvision_weights`: convolution weights map one to one, BatchNorm affine
parameters become GroupNorm affine parameters, and the BatchNorm running statistics and the ``fc``
head have no counterpart. Deliberate deviation: padding is PyTorch's symmetric ``padding=1``
(torchvision-compatible), not flax ``SAME`` which pads asymmetrically on stride-2 convolutions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from gevrm_cli.errors import DatasetFormatError, MissingWeightsError

# ImageNet statistics (torchvision's published normalisation), used with input_norm="imagenet".
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ResNetConfig:
    """Architecture of the image encoder. Defaults are ResNet-34 as in the bridge policy."""

    depths: tuple[int, ...] = (3, 4, 6, 3)
    """Basic blocks per stage (ResNet-34: 3, 4, 6, 3; ResNet-18: 2, 2, 2, 2)."""
    base_width: int = 64
    """Filters of the stem and first stage; stage i has base_width * 2**i."""
    groups: int = 4
    """GroupNorm groups (bridge: 4)."""
    act: str = "swish"
    """Activation: swish (bridge) or relu (torchvision)."""
    add_spatial_coordinates: bool = True
    """Append row/column coordinate channels in [-1, 1] to the input (bridge: True)."""
    input_norm: str = "bridge"
    """How [0, 1] pixels are scaled: bridge (x*2-1, i.e. x/127.5-1 on uint8) or imagenet (mean/std)."""
    in_channels: int = 3
    """Image channels (6: observation and goal stacked, the bridge policy's early goal fusion)."""
    pooling: str = "avg"
    """Feature head: avg (bridge: global average pooling, ``widths[-1]`` features) or spatial_softmax
    (expected image x/y of each channel's softmax map, ``2 * widths[-1]`` features; Levine et al. 2016).
    Tiny encoders at 64 px need spatial_softmax: averaging throws away *where* the gripper is."""

    def __post_init__(self) -> None:
        self.depths = tuple(int(d) for d in self.depths)
        if self.in_channels not in (3, 6):
            raise ValueError(f"in_channels={self.in_channels}: must be 3 (one image) or 6 (image and goal)")
        if not self.depths or any(d < 1 for d in self.depths):
            raise ValueError(f"depths={self.depths!r}: need at least one stage, each with >= 1 block")
        if self.base_width < self.groups or self.base_width % self.groups:
            raise ValueError(f"base_width={self.base_width}: must be a multiple of groups={self.groups}")
        if self.act not in ("swish", "relu"):
            raise ValueError(f"act={self.act!r}: must be swish or relu")
        if self.input_norm not in ("bridge", "imagenet"):
            raise ValueError(f"input_norm={self.input_norm!r}: must be bridge or imagenet")
        if self.pooling not in ("avg", "spatial_softmax"):
            raise ValueError(f"pooling={self.pooling!r}: must be avg or spatial_softmax")

    @property
    def widths(self) -> tuple[int, ...]:
        return tuple(self.base_width * 2**i for i in range(len(self.depths)))

    @property
    def out_dim(self) -> int:
        return self.widths[-1] * (2 if self.pooling == "spatial_softmax" else 1)


def _act(name: str) -> nn.Module:
    return nn.SiLU() if name == "swish" else nn.ReLU()


class BasicBlock(nn.Module):
    """conv3x3 → GN → act → conv3x3 → GN, plus (projection) shortcut, then act (He et al. 2016)."""

    def __init__(self, c_in: int, c_out: int, stride: int, groups: int, act: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.GroupNorm(groups, c_out, eps=1e-5)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.GroupNorm(groups, c_out, eps=1e-5)
        self.act = _act(act)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            # Named like torchvision: downsample.0 (conv1x1), downsample.1 (norm).
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.GroupNorm(groups, c_out, eps=1e-5)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        residual = x if self.downsample is None else self.downsample(x)
        return self.act(residual + y)


class ResNetEncoder(nn.Module):
    """Images (B, C, H, W) float in [0, 1] → features (B, out_dim): global average pooling, or
    spatial-softmax keypoints with ``pooling="spatial_softmax"`` (C = ``in_channels``, 3 or 6)."""

    def __init__(self, config: ResNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or ResNetConfig()
        c_in = cfg.in_channels + (2 if cfg.add_spatial_coordinates else 0)
        w = cfg.widths
        self.conv1 = nn.Conv2d(c_in, w[0], 7, 2, 3, bias=False)
        self.bn1 = nn.GroupNorm(cfg.groups, w[0], eps=1e-5)
        self.act = _act(cfg.act)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        prev = w[0]
        for i, (depth, width) in enumerate(zip(cfg.depths, w)):
            blocks = [
                BasicBlock(
                    prev if j == 0 else width, width, 2 if (j == 0 and i > 0) else 1, cfg.groups, cfg.act
                )
                for j in range(depth)
            ]
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            prev = width
        mean, std = (
            (IMAGENET_MEAN, IMAGENET_STD) if cfg.input_norm == "imagenet" else ((0.5,) * 3, (0.5,) * 3)
        )
        self.register_buffer("pixel_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                # bridge: kaiming_normal conv init, no bias
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @property
    def out_dim(self) -> int:
        return self.config.out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        c = self.config.in_channels
        if images.ndim != 4 or images.shape[1] != c:
            raise ValueError(f"expected images of shape (B, {c}, H, W), got {tuple(images.shape)}")
        reps = c // 3
        x = (images - self.pixel_mean.repeat(1, reps, 1, 1)) / self.pixel_std.repeat(1, reps, 1, 1)
        if self.config.add_spatial_coordinates:
            b, _, h, w = x.shape
            # bridge AddSpatialCoordinates: channel 0 = row (y), channel 1 = column (x), each in [-1, 1]
            ys = (
                torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
                .view(1, 1, h, 1)
                .expand(b, 1, h, w)
            )
            xs = (
                torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
                .view(1, 1, 1, w)
                .expand(b, 1, h, w)
            )
            x = torch.cat([x, ys, xs], dim=1)  # (B, 5, H, W)
        x = self.maxpool(self.act(self.bn1(self.conv1(x))))
        for i in range(len(self.config.depths)):
            x = getattr(self, f"layer{i + 1}")(x)
        if self.config.pooling == "spatial_softmax":
            return spatial_softmax(x)  # (B, 2C): where each feature fires
        return x.mean(dim=(2, 3))  # (B, out_dim): pooling "avg"


def spatial_softmax(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) → (B, 2C): per channel, the expected (x, y) in [-1, 1] under softmax over H·W.

    Levine et al. 2016 ("End-to-end training of deep visuomotor policies"); robomimic's default head.
    """
    b, c, h, w = x.shape
    attn = torch.softmax(x.reshape(b, c, h * w), dim=-1).view(b, c, h, w)
    ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
    ey = (attn.sum(dim=3) * ys).sum(dim=-1)  # (B, C)
    ex = (attn.sum(dim=2) * xs).sum(dim=-1)  # (B, C)
    return torch.cat([ex, ey], dim=1)


# --------------------------------------------------------------------------------------------------
# Loading torchvision ImageNet weights from a local file.


@dataclass
class WeightsReport:
    """What :func:`load_torchvision_weights` did with each key."""

    loaded: list[str]
    adapted: list[str]
    """Keys copied partially (conv1 with extra coordinate channels: RGB filters copied, rest zero)."""
    skipped_groupnorm: list[str]
    """BatchNorm running statistics (running_mean/var, num_batches_tracked): GroupNorm has none."""
    skipped_other: list[str]
    """Keys of the source with no counterpart here (the fc head, deeper stages)."""
    shape_mismatch: list[str]
    missing: list[str]
    """Our keys the source did not provide (they keep their initialisation)."""


def load_torchvision_weights(
    encoder: ResNetEncoder, state_dict: dict[str, torch.Tensor], strict_shapes: bool = False
) -> WeightsReport:
    """Copy the matching subset of a torchvision resnet state dict into ``encoder`` (in place).

    ``strict_shapes`` raises ValueError on a shape mismatch instead of reporting it.
    """
    ours = encoder.state_dict()
    loaded, adapted, skipped_gn, skipped_other, mismatch = [], [], [], [], []
    new = {}
    for key, value in state_dict.items():
        if key.endswith(("running_mean", "running_var", "num_batches_tracked")):
            skipped_gn.append(key)
            continue
        if key not in ours:
            skipped_other.append(key)
            continue
        target = ours[key]
        if tuple(value.shape) == tuple(target.shape):
            new[key] = value.to(target.dtype)
            loaded.append(key)
        elif key == "conv1.weight" and value.shape[1] == 3 and value.shape[0] == target.shape[0]:
            w = torch.zeros_like(target)
            w[:, :3] = value.to(target.dtype)  # coordinate channels start at zero: same output as torchvision
            new[key] = w
            adapted.append(key)
        else:
            if strict_shapes:
                raise ValueError(
                    f"{key}: shape {tuple(value.shape)} in the file, {tuple(target.shape)} in the model"
                )
            mismatch.append(key)
    encoder.load_state_dict(new, strict=False)
    missing = sorted(set(ours) - set(new))
    return WeightsReport(loaded, adapted, skipped_gn, skipped_other, mismatch, missing)


def load_torchvision_file(encoder: ResNetEncoder, path: str | Path) -> WeightsReport:
    """Load a torchvision ``resnet34-*.pth`` (or .safetensors) from disk into ``encoder``."""
    path = Path(path)
    if not path.is_file():
        raise MissingWeightsError(
            "resnet34 ImageNet weights",
            searched=[str(path)],
            url="https://download.pytorch.org/models/resnet34-b627a593.pth",
        )
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise DatasetFormatError(path, f"not a readable state dict ({type(e).__name__}: {e})") from None
    if not isinstance(sd, dict):
        raise DatasetFormatError(path, "expected a state dict (mapping of names to tensors)")
    return load_torchvision_weights(encoder, sd)


__all__ = [
    "BasicBlock",
    "ResNetConfig",
    "ResNetEncoder",
    "WeightsReport",
    "load_torchvision_file",
    "load_torchvision_weights",
    "spatial_softmax",
]
