"""The paper's five perturbations: bounds, direction, determinism, resampling and tensor layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gevrm_cli.perturb import (
    PERTURBATIONS,
    Perturber,
    apply_params,
    apply_perturbation,
    sample_params,
)


def _image(size: int = 200) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = rng.integers(40, 220, size=(size, size, 3), dtype=np.uint8)
    img[size // 2 - 10 : size // 2 + 10, size // 2 - 10 : size // 2 + 10] = 255  # a bright marker
    return img


def _marker_center(img: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(img.min(axis=-1) == 255)
    return np.array([ys.mean(), xs.mean()])


def test_shift_moves_up_left_within_a_tenth():
    img = _image()
    for seed in range(20):
        p = sample_params("shift", np.random.default_rng(seed), (200, 200))
        assert 0 <= p["dx"] <= 0.1 and 0 <= p["dy"] <= 0.1
        out = apply_params(img, "shift", p)
        dy, dx = _marker_center(out) - _marker_center(img)
        assert dx == pytest.approx(-p["dx"] * 200, abs=1.0) and dy == pytest.approx(-p["dy"] * 200, abs=1.0)


def test_rotation_is_counter_clockwise_up_to_30_degrees():
    img = np.zeros((200, 200, 3), np.uint8)
    img[95:105, 170:190] = 255  # marker right of the centre
    for seed in range(10):
        p = sample_params("rotation", np.random.default_rng(seed), (200, 200))
        assert 0 <= p["angle"] <= 30
    out = apply_params(img, "rotation", {"angle": 30.0})
    ys, xs = np.nonzero(out.max(axis=-1) > 200)
    # counter-clockwise on screen: a point right of the centre moves up (smaller row index)
    assert ys.mean() < 90 and xs.mean() < 180


def test_color_factors_bounded_and_identity_at_one():
    img = _image()
    for seed in range(20):
        p = sample_params("color", np.random.default_rng(seed), (200, 200))
        assert all(1 / 3 - 1e-9 <= v <= 3 + 1e-9 for v in p.values())
    ident = apply_params(
        img, "color", {"brightness": 1.0, "contrast": 1.0, "saturation": 1.0, "sharpness": 1.0}
    )
    assert np.abs(ident.astype(int) - img).max() <= 1
    dark = apply_params(
        img, "color", {"brightness": 0.5, "contrast": 1.0, "saturation": 1.0, "sharpness": 1.0}
    )
    assert dark.mean() == pytest.approx(img.mean() * 0.5, rel=0.02)


@pytest.mark.parametrize("size", [200, 100, 64])
def test_occlusion_blocks_count_and_size_scale(size):
    img = np.full((size, size, 3), 128, np.uint8)
    for seed in range(20):
        p = sample_params("occlusion", np.random.default_rng(seed), (size, size))
        assert 1 <= len(p["blocks"]) <= 3
        for _, _, bh, bw in p["blocks"]:
            assert 1 <= bh <= round(60 * size / 200) and 1 <= bw <= round(60 * size / 200)
        out = apply_params(img, "occlusion", p)
        black = (out == 0).all(axis=-1).sum()
        assert 0 < black <= 3 * round(60 * size / 200) ** 2


def test_noise_changes_only_blocks():
    img = np.full((200, 200, 3), 128, np.uint8)
    out = apply_perturbation(img, "noise", np.random.default_rng(3))
    changed = (out != img).any(axis=-1)
    assert 0 < changed.sum() <= 3 * 60 * 60


@pytest.mark.parametrize("kind", PERTURBATIONS)
def test_perturber_deterministic_and_resampling(kind):
    img = _image(96)
    a, b = Perturber(kind, seed=7), Perturber(kind, seed=7)
    assert np.array_equal(a(img), b(img))
    first = a(img)
    b.reset("subtask")
    second = b(img)
    if kind == "noise":  # resampled every step by default
        assert not np.array_equal(a(img), first)
    else:
        assert np.array_equal(a(img), first)  # fixed within a subtask
        assert not np.array_equal(second, first)  # new draw after the subtask boundary
    c = Perturber(kind, seed=7, resample="episode")
    x = c(img)
    c.reset("subtask")
    assert np.array_equal(c(img), x)
    c.reset("episode")
    assert not np.array_equal(c(img), x)


@pytest.mark.parametrize("kind", PERTURBATIONS)
def test_torch_layouts_match_numpy(kind):
    img = _image(64)
    p = sample_params(kind, np.random.default_rng(1), (64, 64))
    ref = apply_params(img, kind, p)
    hwc = apply_params(torch.from_numpy(img), kind, p)
    chw = apply_params(torch.from_numpy(img).permute(2, 0, 1), kind, p)
    batch = apply_params(torch.from_numpy(np.stack([img, img])).permute(0, 3, 1, 2), kind, p)
    assert isinstance(hwc, torch.Tensor) and hwc.dtype == torch.uint8
    assert np.array_equal(hwc.numpy(), ref)
    assert np.array_equal(chw.permute(1, 2, 0).numpy(), ref)
    assert batch.shape == (2, 3, 64, 64) and np.array_equal(batch[1].permute(1, 2, 0).numpy(), ref)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="perturbation"):
        Perturber("blur")
    with pytest.raises(ValueError, match="resample"):
        Perturber("shift", resample="never")
    with pytest.raises(TypeError):
        apply_params(np.zeros((8, 8, 3), np.float32), "shift", {"dx": 0.0, "dy": 0.0})
    with pytest.raises(ValueError, match="shape"):
        apply_params(np.zeros((8, 8), np.uint8), "shift", {"dx": 0.0, "dy": 0.0})


def test_two_camera_sizes_keep_their_own_draws():
    p = Perturber("occlusion", seed=0)
    big, small = _image(200), _image(84)
    a, b = p(big), p(small)
    assert np.array_equal(p(big), a) and np.array_equal(p(small), b)  # alternating sizes: no redraw
