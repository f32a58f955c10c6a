"""Random frame masks for planner training (Open-Sora's MaskGenerator with GEVRM's ratios).

GEVRM paper §4.1 "Random mask mechanism": training randomly unmasks the first frame, the first h
frames, the last frame(s), head+tail, or arbitrary frames; "the unmasking of the first h frames is
assigned the greatest weight, specifically 75%" (appendix table: quarter_head 0.75, …). Semantics
as docs/opensora.md §4: masks are over LATENT frames, ``True = generated`` (noised, in the loss),
``False = clean conditioning frame``; one type per sample, walked in a fixed order, identity last
with the leftover probability.

Fixes over upstream (docs/conventions.md §10): ``Tq = max(1, T // 4)`` so the quarter types work for T = 2, 3
(upstream crashes on ``randint(1, 0)``); every mask of T >= 2 keeps at least one generated frame
(head_tail types on T = 2 fall back to the head frame); randomness comes from an explicit
``torch.Generator``; the caller's ratio dict is copied, never mutated.

Inference conditions on a fixed prefix: Algorithm 1 gives the planner 5 pixel frames = 2 latent
frames. ``quarter_head`` conditions 1..max(1, T//4) latents, so at 17-frame clips (T = 5) that
pattern is never drawn by it (0.1 % of all masks, from ``random``) and at 51 frames (T = 15) in a
quarter of them. The extra type ``condition_prefix`` conditions exactly the first C latents, C drawn
uniformly from ``condition_latents`` (LATENT frames), so the test-time pattern has a rate that does
not depend on the clip length. :meth:`MaskGenerator.prefix_rate` is the exact probability of the
pattern "first C latents given, the rest generated"; a planner *trains on* C at length T when that
rate is at least :data:`MIN_CONDITION_RATE` (checked by :func:`check_condition_latents` when a
planner is trained and before goals are generated).

    gen = MaskGenerator(MaskConfig())                     # GEVRM ratios
    mask = gen.get_masks(batch=8, num_frames=15, generator=g)    # (8, 15) bool
    gen.prefix_rate(num_frames=15, cond=2)                # 0.25...: P(mask == [F, F, T, ..., T])
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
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
    "condition_prefix",
)

MIN_CONDITION_RATE = 0.10
"""A planner trains on "first C latents given" at length T when at least this fraction of its
training masks is exactly that pattern (``MaskGenerator.prefix_rate``)."""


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
    condition_prefix: float = 0.0
    """Exactly the first C latent frames, C uniform over ``condition_latents`` (values < T): the
    test-time conditioning pattern. Not in the paper's table (0 keeps its ratios); the embedded
    recipe moves 0.25 of quarter_head here, so "first h frames" keeps its 75 %."""
    condition_latents: list[int] = field(default_factory=lambda: [2])
    """Condition lengths in LATENT frames that condition_prefix draws (2 = Algorithm 1's 5 pixel
    frames with the Open-Sora VAE: 1 + 4k pixel frames -> 1 + k latents). Open-Sora's
    ``condition_frame_length`` is in latents; reading the paper's 5 as pixel frames is our choice."""

    def __post_init__(self) -> None:
        validate_ratios(self.as_dict())
        lat = list(self.condition_latents)
        if not lat or any(int(c) != c or c < 1 for c in lat):
            raise ConfigError(
                "masks.condition_latents", lat, "must be a non-empty list of latent counts >= 1"
            )
        self.condition_latents = sorted({int(c) for c in lat})

    def as_dict(self) -> dict[str, float]:
        """The type -> probability table (without ``condition_latents``)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self) if f.name in MASK_TYPES}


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


def _random_prefix_prob(T: int, C: int) -> float:
    """``random`` type: each frame is clean with rate r ~ U(0.1, 0.9); an all-clean draw gets its
    last frame generated. P(prefix C) = E[r^C (1-r)^(T-C)] (+ E[r^T] when C = T - 1)."""
    r = np.polynomial.Polynomial([0.0, 1.0])
    f = r**C * (1 - r) ** (T - C)
    if C == T - 1:
        f = f + r**T
    F = f.integ()
    return float((F(0.9) - F(0.1)) / 0.8)


def check_condition_latents(masks: MaskConfig, num_latents: int, what: str = "planner.masks") -> None:
    """Raise a one-line ConfigError unless every ``masks.condition_latents`` C is trained on at
    clips of ``num_latents`` latent frames (C < T and prefix rate >= MIN_CONDITION_RATE)."""
    gen = MaskGenerator(masks)
    for c in masks.condition_latents:
        if c >= num_latents:
            raise ConfigError(
                f"{what}.condition_latents", masks.condition_latents,
                f"{c} condition latent frames leave nothing to generate in clips of {num_latents} latent frames",
            )  # fmt: skip
        rate = gen.prefix_rate(num_latents, c)
        if rate < MIN_CONDITION_RATE:
            raise ConfigError(
                f"{what}.condition_prefix", masks.condition_prefix,
                f"the first {c} latent frames are the whole conditioning in {rate:.2%} of training masks at "
                f"{num_latents} latent frames (need >= {MIN_CONDITION_RATE:.0%}); raise condition_prefix",
            )  # fmt: skip


def _dev(g: torch.Generator | None) -> torch.device | None:
    """Draw on the generator's device (a CUDA generator cannot fill a CPU tensor)."""
    return g.device if g is not None else None


class MaskGenerator:
    """Draws (B, T) bool masks; True = generated frame, False = clean conditioning frame."""

    def __init__(
        self,
        ratios: MaskConfig | Mapping[str, float] | None = None,
        condition_latents: list[int] | None = None,
    ) -> None:
        if ratios is None:
            ratios = MaskConfig()
        raw = ratios.as_dict() if isinstance(ratios, MaskConfig) else dict(ratios)
        if condition_latents is None:
            condition_latents = ratios.condition_latents if isinstance(ratios, MaskConfig) else [2]
        self.condition_latents = tuple(sorted({int(c) for c in condition_latents}))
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
        elif kind == "condition_prefix":
            choices = self._prefix_choices(T)
            c = choices[_randint(0, len(choices) - 1, g)] if choices else 1  # none fits: the first frame
            mask[:c] = False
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

    def _prefix_choices(self, T: int) -> list[int]:
        return [c for c in self.condition_latents if c < T]

    def prefix_rate(self, num_frames: int, cond: int) -> float:
        """Exact P(mask == first ``cond`` latents clean, the other ``num_frames - cond`` generated).

        Sums, over the mask types, the type's probability times the chance that its draw is exactly
        that prefix (derived from :meth:`make_mask`; ``tests/models/test_masks.py`` checks it
        against sampled masks for every type).
        """
        T, C = int(num_frames), int(cond)
        if T <= 1 or not 1 <= C < T:
            return 0.0
        tq = max(1, T // 4)
        p: dict[str, float] = {
            "quarter_head": 1.0 / tq if tq >= C else 0.0,
            "quarter_random": 1.0 / tq / (T - C + 1) if tq >= C else 0.0,
            "quarter_head_tail": 1.0 if T == 2 else 0.0,  # T = 2 falls back to the head frame
            "image_random": 1.0 / T if C == 1 else 0.0,
            "image_head": 1.0 if C == 1 else 0.0,
            "image_head_tail": 1.0 if T == 2 else 0.0,
            "intepolate": 0.5 if T == 2 else 0.0,  # offset 0 of every-other-frame, T = 2: frame 0 only
            "random": _random_prefix_prob(T, C),
        }
        choices = self._prefix_choices(T)
        p["condition_prefix"] = 1.0 / len(choices) if C in choices else float(not choices and C == 1)
        return float(sum(self.ratios.get(name, 0.0) * q for name, q in p.items()))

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
