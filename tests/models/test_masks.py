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
