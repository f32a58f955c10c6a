"""LPIPS v0.1 with the AlexNet backbone (``lpips.LPIPS(net='alex')``, docs/metrics.md §3).

Parameter names: the backbone is torchvision AlexNet's ``features.{0,3,6,8,10}.{weight,bias}``
(loaded from ``alexnet-owt-7be5be79.pth``, whose ``classifier.*`` tensors are ignored); the five
linear heads are lpips' ``lin{k}.model.1.weight`` of shape (1, C_k, 1, 1) (the ``model.0`` slot is
a Dropout, inactive in eval), loaded from lpips' ``weights/v0.1/alex.pth``.

Per layer k (ReLU outputs after conv1…conv5, C = 64, 192, 384, 256, 256): unit-normalise along
channels (f / (‖f‖₂ + 1e-10)), squared difference, 1×1 conv with the non-negative lin weights,
spatial mean; LPIPS is the sum over the five layers. Input is RGB in [−1, 1] (uint8 v ↦ v/127.5 − 1),
passed through lpips' ScalingLayer, which equals ImageNet mean/std normalisation.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from gevrm_cli.metrics.weights import (
    ALEXNET,
    LPIPS_ALEX_LIN,
    ResolvedWeights,
    Verify,
    find_weights,
    load_strict,
    load_torch_state_dict,
)

LPIPS_CHANNELS = (64, 192, 384, 256, 256)
# lpips ScalingLayer constants (on [-1, 1] input).
LPIPS_SHIFT = (-0.030, -0.088, -0.188)
LPIPS_SCALE = (0.458, 0.448, 0.450)
LPIPS_MIN_SIZE = 31  # smallest H/W AlexNet's conv1 + two 3×3/2 max pools accept
_TAPS = (1, 4, 7, 9, 11)  # indices in `features` whose (ReLU) outputs are compared


class _Lin(nn.Module):
    """Dropout → 1×1 conv C→1 without bias; keys ``model.1.weight``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.model = nn.Sequential(
            nn.Dropout(0.5), nn.Conv2d(channels, 1, kernel_size=1, stride=1, padding=0, bias=False)
        )


class LPIPS(nn.Module):
    """LPIPS(alex, v0.1). ``forward(x0, x1)`` on (B, 3, H, W) in [−1, 1] returns (B,) distances."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(  # torchvision alexnet().features without the final max pool
            nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(64, 192, kernel_size=5, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(192, 384, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(384, 256, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.lin0, self.lin1, self.lin2, self.lin3, self.lin4 = (_Lin(c) for c in LPIPS_CHANNELS)
        self.register_buffer("shift", torch.tensor(LPIPS_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(LPIPS_SCALE).view(1, 3, 1, 1), persistent=False)

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                out.append(x)
        return out

    def forward(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        b = x0.shape[0]
        x = (torch.cat([x0, x1], 0) - self.shift) / self.scale  # one backbone pass for both sides
        total = x.new_zeros(b)
        lins = (self.lin0, self.lin1, self.lin2, self.lin3, self.lin4)
        for f, lin in zip(self._taps(x), lins):
            f = f / (f.pow(2).sum(dim=1, keepdim=True).sqrt() + 1e-10)  # unit-normalise channels
            d = (f[:b] - f[b:]).pow(2)  # (B, C, h, w)
            total = total + lin.model(d).mean(dim=(1, 2, 3))  # 1×1 conv → spatial average
        return total


def uint8_to_lpips_input(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) → float32 (B, 3, H, W) in [−1, 1]."""
    return frames.permute(0, 3, 1, 2).to(torch.float32) / 127.5 - 1.0


def lpips_from_state_dicts(
    alexnet: dict[str, torch.Tensor],
    lin: dict[str, torch.Tensor],
    sources: tuple[str, str] = ("alexnet", "lin"),
) -> LPIPS:
    """Build LPIPS from a torchvision AlexNet state dict and lpips' v0.1 ``alex.pth`` (both strict)."""
    m = LPIPS()
    backbone = {k: v for k, v in alexnet.items() if not k.startswith("classifier.")}
    load_strict(
        m.features,
        {k.removeprefix("features."): v for k, v in backbone.items()},
        sources[0],
        "torchvision AlexNet",
    )
    lin_module = nn.ModuleDict({f"lin{i}": getattr(m, f"lin{i}") for i in range(5)})
    load_strict(lin_module, lin, sources[1], "lpips v0.1 alex linear-layer")
    return m.eval()


def load_lpips_with_weights(
    weights_dir: str | Path | None = None, *, download: bool = False, verify: Verify = True
) -> tuple[LPIPS, list[ResolvedWeights]]:
    """LPIPS(alex, v0.1) from ``alexnet-owt-7be5be79.pth`` and ``alex.pth`` (see weights.py for the lookup)."""
    ra = find_weights(ALEXNET, weights_dir, download=download, verify=verify)
    rl = find_weights(LPIPS_ALEX_LIN, weights_dir, download=download, verify=verify)
    m = lpips_from_state_dicts(
        load_torch_state_dict(ra.path), load_torch_state_dict(rl.path), (str(ra.path), str(rl.path))
    )
    return m, [ra, rl]


def load_lpips(
    weights_dir: str | Path | None = None, *, download: bool = False, verify: Verify = True
) -> LPIPS:
    """LPIPS in eval mode, e.g. as a perceptual loss (differentiable; inputs in [−1, 1])."""
    return load_lpips_with_weights(weights_dir, download=download, verify=verify)[0]


def random_lpips(seed: int = 0) -> LPIPS:
    """Random backbone and random non-negative lin weights (tests/benchmarks only)."""
    g = torch.Generator().manual_seed(seed)
    m = LPIPS()
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.Conv2d):
                fan_in = mod.weight[0].numel()
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)
                if mod.bias is not None:
                    mod.bias.zero_()
        for i in range(5):
            w = getattr(m, f"lin{i}").model[1].weight
            w.copy_(torch.rand(w.shape, generator=g) / w.shape[1])
    return m.eval()
