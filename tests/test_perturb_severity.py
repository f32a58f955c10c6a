"""Severity levels of the five image perturbations: each level's documented magnitude, paper unchanged."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from gevrm_cli.perturb import (
    PAPER_LEVEL,
    PERTURBATIONS,
    SEVERITY_LEVELS,
    Perturber,
    apply_params,
    check_severity,
    sample_params,
)

# sha256[:16] of three subtasks' draws of Perturber(kind, seed=11) at 64 px, taken with the code
# before severity levels existed: the default ("paper") must keep drawing exactly these.
PAPER_DRAWS = {
    "shift": "dc3c613eadf19866",
    "rotation": "55bbe2d05a75dfd2",
    "color": "ba99f6a824de0507",
    "occlusion": "cab8268aa2786157",
    "noise": "f9e7a4cd3587e63c",
}


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


@pytest.mark.parametrize("kind", PERTURBATIONS)
@pytest.mark.parametrize("explicit", [False, True])
def test_paper_severity_draws_what_the_paper_setting_always_drew(kind, explicit):
    p = Perturber(kind, seed=11, severity="paper") if explicit else Perturber(kind, seed=11)
    draws = []
    for _ in range(3):
        p.reset("subtask")
        img = np.zeros((64, 64, 3), np.uint8)
        p(img)
        p(img)
        draws.append({k: _plain(v) for k, v in p.params[(64, 64)].items()})
    assert hashlib.sha256(json.dumps(draws, sort_keys=True).encode()).hexdigest()[:16] == PAPER_DRAWS[kind]


def _angle_of_marker(img: np.ndarray) -> float:
    ys, xs = np.nonzero(img.max(axis=-1) > 128)
    c = (img.shape[0] - 1) / 2
    return math.degrees(math.atan2(-(ys.mean() - c), xs.mean() - c))  # CCW on screen is positive


def test_severity_5_rotation_rotates_by_45_degrees_ccw():
    img = np.zeros((201, 201, 3), np.uint8)
    img[97:104, 157:164] = 255  # a marker 60 px right of the centre
    assert _angle_of_marker(img) == pytest.approx(0.0, abs=0.5)
    for level, angle in zip(range(1, 6), (5.0, 10.0, 20.0, 30.0, 45.0)):
        assert SEVERITY_LEVELS["rotation"][level - 1] == angle
        p = Perturber("rotation", seed=level, severity=level)
        out = p(img)
        assert p.params[(201, 201)] == {"angle": angle}
        assert _angle_of_marker(out) == pytest.approx(angle, abs=0.5)


def test_shift_levels_move_up_left_by_the_documented_fraction():
    img = np.zeros((200, 200, 3), np.uint8)
    img[90:110, 90:110] = 255
    for level in range(1, 6):
        f = SEVERITY_LEVELS["shift"][level - 1]
        p = sample_params("shift", np.random.default_rng(0), (200, 200), severity=level)
        assert p == {"dx": f, "dy": f}
        ys, xs = np.nonzero(apply_params(img, "shift", p).max(axis=-1) > 128)
        assert xs.mean() - 99.5 == pytest.approx(-f * 200, abs=1.0)
        assert ys.mean() - 99.5 == pytest.approx(-f * 200, abs=1.0)
    # the paper's maximum is level 4 for every kind's magnitude
    assert (
        SEVERITY_LEVELS["shift"][PAPER_LEVEL - 1] == 0.1
        and SEVERITY_LEVELS["rotation"][PAPER_LEVEL - 1] == 30
    )


def test_color_levels_use_f_or_one_over_f():
    seen = set()
    for seed in range(12):
        for level in range(1, 6):
            f = SEVERITY_LEVELS["color"][level - 1]
            p = sample_params("color", np.random.default_rng(seed), (64, 64), severity=level)
            for v in p.values():
                assert v == pytest.approx(f) or v == pytest.approx(1 / f)
                seen.add(v > 1)
    assert seen == {True, False}  # both brighter and darker factors are drawn


@pytest.mark.parametrize("kind", ["occlusion", "noise"])
@pytest.mark.parametrize("size", [200, 100])
def test_block_levels_have_the_documented_count_and_side(kind, size):
    img = np.full((size, size, 3), 128, np.uint8)
    areas = []
    for level in range(1, 6):
        count, side = SEVERITY_LEVELS[kind][level - 1]
        p = sample_params(kind, np.random.default_rng(level), (size, size), severity=level)
        s = round(side * size / 200)
        assert len(p["blocks"]) == count
        assert all((bh, bw) == (s, s) for _, _, bh, bw in p["blocks"])
        changed = (apply_params(img, kind, p) != img).any(axis=-1)
        areas.append(int(changed.sum()))
        assert 0 < areas[-1] <= count * s * s
    assert areas[-1] > areas[0]


def test_levels_keep_magnitude_fixed_but_positions_random():
    a = sample_params("occlusion", np.random.default_rng(1), (200, 200), severity=3)
    b = sample_params("occlusion", np.random.default_rng(2), (200, 200), severity=3)
    assert [blk[2:] for blk in a["blocks"]] == [blk[2:] for blk in b["blocks"]]
    assert [blk[:2] for blk in a["blocks"]] != [blk[:2] for blk in b["blocks"]]


def test_bad_severity_raises():
    assert check_severity("3") == 3 and check_severity(5) == 5 and check_severity(" Paper ") == "paper"
    for bad in (0, 6, "x", 2.5, None):
        with pytest.raises(ValueError, match="severity"):
            check_severity(bad)
    with pytest.raises(ValueError, match="severity"):
        Perturber("rotation", severity=9)
