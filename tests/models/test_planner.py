"""Planner: the generate() API the closed-loop eval calls, its frame-count errors, and the training loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import Planner, PlannerConfig, frames_to_pixels, pixels_to_frames

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def planner() -> Planner:
    torch.manual_seed(0)
    return Planner(PlannerConfig.tiny())


def test_generate_shapes_dtype_and_seed(planner: Planner) -> None:
    obs = np.random.default_rng(0).integers(0, 256, (2, 1, 32, 32, 3), dtype=np.uint8)
    kw = dict(num_frames=5, steps=2, cfg_scale=3.0)
    a = planner.generate(
        obs, ["open the drawer", "lift the red block"], generator=torch.Generator().manual_seed(0), **kw
    )
    b = planner.generate(
        obs, ["open the drawer", "lift the red block"], generator=torch.Generator().manual_seed(0), **kw
    )
    assert a.shape == (2, 5, 32, 32, 3) and a.dtype == torch.uint8
    assert torch.equal(a, b)
    floats = planner.generate(
        obs[:1].astype(np.float32) / 255.0, ["open the drawer"], num_frames=5, steps=1, cfg_scale=1.0
    )
    assert floats.shape == (1, 5, 32, 32, 3)


def test_generate_decodes_only_the_requested_frames(planner: Planner) -> None:
    obs = np.random.default_rng(2).integers(0, 256, (2, 1, 32, 32, 3), dtype=np.uint8)
    kw = dict(num_frames=5, steps=2, cfg_scale=3.0)
    full = planner.generate(obs, ["a", "b"], generator=torch.Generator().manual_seed(0), **kw)
    last = planner.generate(obs, ["a", "b"], generator=torch.Generator().manual_seed(0), frames=[4], **kw)
    some = planner.generate(obs, ["a", "b"], generator=torch.Generator().manual_seed(0), frames=[1, 3], **kw)
    assert last.shape == (2, 1, 32, 32, 3) and some.shape == (2, 2, 32, 32, 3)
    assert (last.int() - full[:, 4:].int()).abs().max() <= 1  # per-frame 2D decode: same pixels
    assert (some.int() - full[:, [1, 3]].int()).abs().max() <= 1


def test_one_generator_per_clip_gives_each_clip_its_one_clip_result(planner: Planner) -> None:
    """Batched closed-loop planning: clip i of a batch with generators g_0..g_B equals a one-clip call
    with g_i (same noise draws; only float rounding of the batched networks differs)."""
    obs = np.random.default_rng(1).integers(0, 256, (3, 1, 32, 32, 3), dtype=np.uint8)
    ins = ["open the drawer", "lift the red block", "turn on the led"]
    kw = dict(num_frames=5, steps=2, cfg_scale=3.0)
    one = [
        planner.generate(obs[i : i + 1], ins[i : i + 1], generator=torch.Generator().manual_seed(i), **kw)
        for i in range(3)
    ]
    gens = [torch.Generator().manual_seed(i) for i in range(3)]
    batch = planner.generate(obs, ins, generator=gens, **kw)
    diff = (batch.int() - torch.cat(one).int()).abs()
    assert diff.max() <= 1 and (diff > 0).float().mean() < 1e-3  # a rare neighbouring uint8 level
    for i, g in enumerate(gens):  # each generator advanced exactly as in its one-clip call
        ref = torch.Generator().manual_seed(i)
        planner.generate(obs[i : i + 1], ins[i : i + 1], generator=ref, **kw)
        assert torch.equal(g.get_state(), ref.get_state())
    with pytest.raises(ValueError, match="2 generators for 3 clips"):
        planner.generate(obs, ins, generator=gens[:2], **kw)


def test_generate_rejects_illegal_counts(planner: Planner) -> None:
    obs = np.zeros((1, 2, 16, 16, 3), np.uint8)
    with pytest.raises(ConfigError, match="condition_frames=2.*nearest legal count is 1"):
        planner.generate(obs, ["x"], num_frames=17)
    with pytest.raises(ConfigError, match="num_frames=16.*nearest legal count is 17"):
        planner.generate(obs[:, :1], ["x"], num_frames=16)
    with pytest.raises(ConfigError, match="must exceed"):
        planner.generate(np.zeros((1, 5, 16, 16, 3), np.uint8), ["x"], num_frames=5)
    with pytest.raises(ValueError, match="instructions"):
        planner.generate(obs[:, :1], ["a", "b"], num_frames=5)


def test_training_loss_backprops_into_stdit_only(planner: Planner) -> None:
    planner.train()
    frames = torch.randint(0, 256, (2, 9, 16, 16, 3), dtype=torch.uint8)
    loss, info = planner.training_loss(
        frames, ["open the drawer", "push the block"], torch.Generator().manual_seed(0)
    )
    loss.backward()
    assert torch.isfinite(loss) and info["loss"] == pytest.approx(loss.item())
    assert planner.stdit.t_block[1].weight.grad is not None
    assert all(p.grad is None for p in planner.vae.parameters())
    assert not any(k.startswith("text_encoder") for k in planner.state_dict())
    planner.zero_grad(set_to_none=True)
    planner.eval()


def test_the_text_encoder_is_a_plain_attribute_not_a_submodule(planner: Planner) -> None:
    assert "text_encoder" not in dict(planner.named_modules())  # nor in .to(), parameters, DDP buffers
    assert planner.encode_text(["open the drawer"])[0].shape[:2] == (1, 16)
    with pytest.raises(TypeError, match="plain object"):
        Planner(PlannerConfig.tiny(), text_encoder=torch.nn.Linear(1, 1))  # type: ignore[arg-type]


def test_pixel_conversions_roundtrip() -> None:
    u8 = torch.randint(0, 256, (1, 2, 4, 4, 3), dtype=torch.uint8)
    assert torch.equal(pixels_to_frames(frames_to_pixels(u8)), u8)
    with pytest.raises(ValueError, match="expected frames"):
        frames_to_pixels(torch.zeros(2, 4, 4, 3))


def test_config_roundtrips_through_the_loader() -> None:
    cfg = PlannerConfig.tiny()
    again = from_dict(PlannerConfig, to_dict(cfg))
    assert again == cfg
    with pytest.raises(ValueError, match="caption_channels"):
        PlannerConfig.tiny(stdit=cfg.stdit.__class__(**{**to_dict(cfg.stdit), "caption_channels": 48}))
