"""Random frame masks for planner training (Open-Sora's MaskGenerator with GEVRM's ratios).

GEVRM paper §4.1 "Random mask mechanism": training randomly unmasks the first frame, the first h
frames, the last frame(s), head+tail, or arbitrary frames; "the unmasking of the first h frames is
assigned the greatest weight, specifically 75%" (appendix table: quarter_head 0.75, …). Semantics
as opensora.md §4: masks are over LATENT frames, ``True = generated`` (noised, in the loss),
``False = clean conditioning frame``; one type per sample, walked in a fixed order, identity last
with the leftover probability.

Fixes over upstream (house style §10): ``Tq = max(1, T // 4)`` so the quarter types work for T = 2, 3
(upstream crashes on ``randint(1, 0)``); every mask of T >= 2 keeps at least one generated frame
(head_tail types on T = 2 fall back to the head frame); randomness comes from an explicit
``torch.Generator``; the caller's ratio dict is copied, never mutated.

    gen = MaskGenerator(MaskConfig())                     # GEVRM ratios
    mask = gen.get_masks(batch=8, num_frames=15, generator=g)    # (8, 15) bool
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch

from gevrm_cli.errors import ConfigError

# Upstream names (including its spelling "intepolate"), in the order the draw walks them.
MASK_TYPES: tuple[str, ...] = (
    "random",
    "intepolate",
    "quarter_random",
    "quarter_head",
    "quarter_tail",
    "quarter_head_tail",
    "image_random",
    "image_head",
    "image_tail",
    "image_head_tail",
)


@dataclass
class MaskConfig:
    """Probability of each mask type per training sample (defaults: GEVRM appendix table; sum = 1)."""

    random: float = 0.025
    """Each frame conditioned with a random rate r ~ U(0.1, 0.9)."""
    intepolate: float = 0.025
    """Every other frame conditioned (upstream spelling)."""
    quarter_random: float = 0.025
    """A contiguous block of 1..T//4 frames at a random place."""
    quarter_head: float = 0.75
    """The first 1..T//4 frames: "predict the future from the current observations"."""
    quarter_tail: float = 0.025
    """The last 1..T//4 frames."""
    quarter_head_tail: float = 0.05
    """The first and last k frames, k in 1..T//4."""
    image_random: float = 0.0
    """One random frame."""
    image_head: float = 0.025
    """Frame 0."""
    image_tail: float = 0.025
    """The last frame."""
    image_head_tail: float = 0.05
    """First and last frame."""

    def __post_init__(self) -> None:
        validate_ratios(self.as_dict())

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


def validate_ratios(ratios: Mapping[str, float]) -> dict[str, float]:
    """Copy, check names and ranges, and append ``identity`` with the leftover probability."""
    out: dict[str, float] = {}
    for name, p in ratios.items():
        if name not in (*MASK_TYPES, "identity"):
            raise ConfigError(
                f"mask_ratios.{name}", p, f"unknown mask type; choose from {[*MASK_TYPES, 'identity']}"
            )
        if not 0.0 <= float(p) <= 1.0:
            raise ConfigError(f"mask_ratios.{name}", p, "must be in [0, 1]")
        out[name] = float(p)
    total = sum(out.values())
    if "identity" not in out:
        if total > 1.0 + 1e-6:
            raise ConfigError("mask_ratios", dict(ratios), f"probabilities sum to {total:.6f} > 1")
        out["identity"] = max(0.0, 1.0 - total)
    elif abs(total - 1.0) > 1e-6:
        raise ConfigError("mask_ratios", dict(ratios), f"probabilities sum to {total:.6f}, expected 1")
    return out


def _randint(lo: int, hi: int, g: torch.Generator | None) -> int:
    """Inclusive on both ends, like Python's random.randint."""
    return int(torch.randint(lo, hi + 1, (1,), generator=g, device=_dev(g)).item())


def _dev(g: torch.Generator | None) -> torch.device | None:
    """Draw on the generator's device (a CUDA generator cannot fill a CPU tensor)."""
    return g.device if g is not None else None


class MaskGenerator:
    """Draws (B, T) bool masks; True = generated frame, False = clean conditioning frame."""

    def __init__(self, ratios: MaskConfig | Mapping[str, float] | None = None) -> None:
        if ratios is None:
            ratios = MaskConfig()
        raw = ratios.as_dict() if isinstance(ratios, MaskConfig) else dict(ratios)
        self.ratios = validate_ratios(raw)
        names = [n for n in (*MASK_TYPES, "identity") if n in self.ratios]
        self.names = tuple(names)
        cum, acc = [], 0.0
        for n in names:
            acc += self.ratios[n]
            cum.append(acc)
        self._cum = tuple(cum)

    def draw_type(self, generator: torch.Generator | None = None) -> str:
        u = float(torch.rand((), generator=generator, device=_dev(generator)))
        for name, c in zip(self.names, self._cum):
            if u < c:
                return name
        return "identity"  # float slack

    def make_mask(self, kind: str, num_frames: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """One (T,) mask of the given type. T <= 1 (an image) is always fully generated."""
        T = num_frames
        mask = torch.ones(T, dtype=torch.bool)
        if T <= 1 or kind == "identity":
            return mask
        tq = max(1, T // 4)
        g = generator
        if kind == "quarter_random":
            k = _randint(1, tq, g)
            p = _randint(0, T - k, g)
            mask[p : p + k] = False
        elif kind == "quarter_head":
            mask[: _randint(1, tq, g)] = False
        elif kind == "quarter_tail":
            mask[T - _randint(1, tq, g) :] = False
        elif kind == "quarter_head_tail":
            kmax = min(tq, (T - 1) // 2)
            if kmax < 1:  # T = 2: head and tail would leave nothing to generate
                mask[0] = False
            else:
                k = _randint(1, kmax, g)
                mask[:k] = False
                mask[T - k :] = False
        elif kind == "image_random":
            mask[_randint(0, T - 1, g)] = False
        elif kind == "image_head":
            mask[0] = False
        elif kind == "image_tail":
            mask[-1] = False
        elif kind == "image_head_tail":
            mask[0] = False
            if T > 2:
                mask[-1] = False
        elif kind == "intepolate":
            mask[_randint(0, 1, g) :: 2] = False
        elif kind == "random":
            r = 0.1 + 0.8 * float(torch.rand((), generator=g, device=_dev(g)))
            mask = (torch.rand(T, generator=g, device=_dev(g)) > r).cpu()
            if not mask.any():
                mask[-1] = True
        else:
            raise ValueError(f"unknown mask type {kind!r}")
        return mask

    def get_masks(
        self,
        batch: int,
        num_frames: int,
        generator: torch.Generator | None = None,
        device: torch.device | None = None,
    ) -> torch.Tensor:
        """(batch, num_frames) bool; one type drawn per sample."""
        if num_frames < 1:
            raise ValueError(f"num_frames={num_frames} must be >= 1")
        rows = [self.make_mask(self.draw_type(generator), num_frames, generator) for _ in range(batch)]
        return torch.stack(rows).to(device) if device is not None else torch.stack(rows)
