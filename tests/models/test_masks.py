"""MaskGenerator: each type conditions the right frames, GEVRM ratios hold, edge sizes, no mutation."""

from __future__ import annotations

import math

import pytest
import torch

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.masks import MASK_TYPES, MaskConfig, MaskGenerator

GEN = MaskGenerator(MaskConfig())


def _g(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _cond(mask: torch.Tensor) -> list[int]:
    return [i for i, m in enumerate(mask.tolist()) if not m]


def test_fixed_types_condition_expected_frames() -> None:
    g = _g()
    assert _cond(GEN.make_mask("identity", 15, g)) == []
    assert _cond(GEN.make_mask("image_head", 15, g)) == [0]
    assert _cond(GEN.make_mask("image_tail", 15, g)) == [14]
    assert _cond(GEN.make_mask("image_head_tail", 15, g)) == [0, 14]
    assert len(_cond(GEN.make_mask("image_random", 15, g))) == 1


@pytest.mark.parametrize("T", [2, 3, 4, 5, 15, 30])
def test_quarter_types(T: int) -> None:
    g, tq = _g(1), max(1, T // 4)
    for _ in range(40):
        head = _cond(GEN.make_mask("quarter_head", T, g))
        assert 1 <= len(head) <= tq and head == list(range(len(head)))
        tail = _cond(GEN.make_mask("quarter_tail", T, g))
        assert 1 <= len(tail) <= tq and tail == list(range(T - len(tail), T))
        blk = _cond(GEN.make_mask("quarter_random", T, g))
        assert 1 <= len(blk) <= tq and blk == list(range(blk[0], blk[0] + len(blk)))
        ht = GEN.make_mask("quarter_head_tail", T, g)
        assert ht.any(), "something must remain to generate"
        if T >= 3:
            k = len(_cond(ht)) // 2
            assert _cond(ht) == [*range(k), *range(T - k, T)]


def test_interpolate_and_random() -> None:
    g = _g(2)
    for _ in range(20):
        c = _cond(GEN.make_mask("intepolate", 9, g))
        assert c in ([0, 2, 4, 6, 8], [1, 3, 5, 7])
        m = GEN.make_mask("random", 9, g)
        assert m.any()


@pytest.mark.parametrize("T", [1, 2, 3])
def test_tiny_lengths_never_crash_and_keep_a_generated_frame(T: int) -> None:
    g = _g(3)
    for kind in (*MASK_TYPES, "identity"):
        for _ in range(20):
            m = GEN.make_mask(kind, T, g)
            assert m.shape == (T,) and m.any()
    if T == 1:
        assert GEN.get_masks(8, 1, g).all(), "images are never conditioned"


def test_gevrm_ratios_hold_over_many_draws() -> None:
    ratios = MaskConfig().as_dict()
    assert math.isclose(sum(ratios.values()), 1.0) and GEN.ratios["identity"] == 0.0
    n, g = 8000, _g(4)
    counts: dict[str, int] = {}
    for _ in range(n):
        k = GEN.draw_type(g)
        counts[k] = counts.get(k, 0) + 1
    for name, p in ratios.items():
        sd = math.sqrt(n * p * (1 - p))
        assert abs(counts.get(name, 0) - n * p) <= 4 * sd + 1, (name, counts.get(name, 0), n * p)
    assert counts.get("image_random", 0) == 0


def test_get_masks_shape_and_head_dominance() -> None:
    m = GEN.get_masks(400, 15, _g(5))
    assert m.shape == (400, 15) and m.dtype == torch.bool
    head_only = (~m[:, 0]) & m[:, -1]  # first frame conditioned, last generated
    assert head_only.float().mean() > 0.7


def test_seeded_and_caller_dict_untouched() -> None:
    ratios = {"quarter_head": 0.5, "image_head": 0.25}
    before = dict(ratios)
    gen = MaskGenerator(ratios)
    assert ratios == before and gen.ratios["identity"] == pytest.approx(0.25)
    torch.testing.assert_close(gen.get_masks(16, 7, _g(9)), gen.get_masks(16, 7, _g(9)))


def test_bad_ratios_raise() -> None:
    with pytest.raises(ConfigError, match="unknown mask type"):
        MaskGenerator({"interpolate": 0.1})
    with pytest.raises(ConfigError, match="sum to"):
        MaskGenerator({"quarter_head": 0.8, "image_head": 0.3})
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        MaskConfig(quarter_head=1.5)


# ------------------------------------------------------------------ the test-time conditioning pattern


def _prefix_freq(gen: MaskGenerator, T: int, C: int, n: int, seed: int) -> float:
    want = torch.ones(T, dtype=torch.bool)
    want[:C] = False
    masks = gen.get_masks(n, T, generator=_g(seed))
    return float((masks == want).all(dim=1).float().mean())


@pytest.mark.parametrize("T", [2, 3, 5, 15])
def test_prefix_rate_matches_sampled_masks_for_every_type(T: int) -> None:
    # Each type alone (probability 1), so every branch of prefix_rate is checked against make_mask.
    for kind in (*MASK_TYPES, "identity"):
        gen = MaskGenerator({kind: 1.0}, condition_latents=[1, 2])
        for C in range(1, T):
            p, n = gen.prefix_rate(T, C), 3000
            freq = _prefix_freq(gen, T, C, n, seed=T * 100 + C)
            sd = math.sqrt(max(p * (1 - p), 1e-4) / n)
            assert abs(freq - p) <= 4 * sd + 1e-3, (kind, T, C, freq, p)


def test_condition_prefix_gives_the_stated_rate_at_every_clip_length() -> None:
    from gevrm_cli.models.masks import MIN_CONDITION_RATE
    from gevrm_cli.models.planner import PlannerConfig

    gen = MaskGenerator(PlannerConfig.tiny().masks)  # the embedded recipe's split: condition_prefix 0.25
    for T in (3, 5, 9, 15, 30):
        assert gen.prefix_rate(T, 2) >= 0.25 >= MIN_CONDITION_RATE
    assert _prefix_freq(gen, 5, 2, 4000, seed=7) == pytest.approx(gen.prefix_rate(5, 2), abs=0.03)
    paper = MaskGenerator(MaskConfig())  # the paper's table: 2 of 5 latents (17 frames) almost never
    assert paper.prefix_rate(5, 2) < 0.002 and paper.prefix_rate(15, 2) == pytest.approx(0.25, abs=0.005)
    # condition_latents that do not fit a clip: the first frame instead, never a full mask
    short = MaskGenerator({"condition_prefix": 1.0}, condition_latents=[4])
    assert _cond(short.make_mask("condition_prefix", 3, _g())) == [0]


def test_check_condition_latents_refuses_untrained_conditioning() -> None:
    from gevrm_cli.models.masks import check_condition_latents

    check_condition_latents(MaskConfig(), 15)  # paper ratios at 51 frames: 25 %
    with pytest.raises(ConfigError, match="0.0[0-9]% of training masks at 5 latent frames"):
        check_condition_latents(MaskConfig(), 5)
    check_condition_latents(MaskConfig(quarter_head=0.5, condition_prefix=0.25), 5)
    with pytest.raises(ConfigError, match="leave nothing to generate"):
        check_condition_latents(MaskConfig(quarter_head=0.5, condition_prefix=0.25), 2)
    with pytest.raises(ConfigError, match="condition_latents"):
        MaskConfig(condition_latents=[0])
