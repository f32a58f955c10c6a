"""STDiT3: shapes, release sizes, x_mask (t=0) conditioning, caption masking/null, RoPE, pos-emb layout."""

from __future__ import annotations

import math

import pytest
import torch

from gevrm_cli.models.stdit import (
    STDIT_PRESETS,
    PositionEmbedding2D,
    RotaryEmbedding,
    STDiT3,
    STDiTConfig,
    count_parameters,
    timestep_embedding,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model() -> STDiT3:
    torch.manual_seed(0)
    m = STDiT3(STDiTConfig.from_preset("tiny"))
    # Open-Sora zero-inits temporal blocks (identity) and the fps MLP output; perturb so tests see them.
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return m.eval()


def _inputs(b: int = 2, t: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    y_mask = torch.ones(b, 16, dtype=torch.bool)
    y_mask[:, 6:] = False
    return dict(
        x=torch.randn(b, 4, t, 6, 8, generator=g),
        timestep=torch.rand(b, generator=g) * 1000,
        y=torch.randn(b, 16, 32, generator=g),
        y_mask=y_mask,
        fps=torch.full((b,), 30.0),
    )


def test_output_shape_and_odd_sizes(model: STDiT3) -> None:
    inp = _inputs()
    out = model(**inp)
    assert out.shape == (2, 8, 3, 6, 8) and out.dtype == torch.float32
    inp["x"] = torch.randn(2, 4, 1, 5, 7)  # odd latent size is padded then cropped
    assert model(**inp).shape == (2, 8, 1, 5, 7)


@pytest.mark.parametrize("name", sorted(STDIT_PRESETS))
def test_presets_build(name: str) -> None:
    cfg = STDiTConfig.from_preset(name)
    if cfg.hidden_size <= 192:  # the big ones are covered by the XL/2 size test (slow to build)
        with torch.device("meta"):
            assert count_parameters(STDiT3(cfg)) > 0


def test_xl2_matches_release_sizes() -> None:
    """STDiT3-XL/2: ≈1.209 B numel in the checkpoint, 56 blocks of 21.26 M (opensora.md §1.1)."""
    with torch.device("meta"):
        m = STDiT3(STDiTConfig.from_preset("XL/2"))
    assert count_parameters(m, include_buffers=True) == 1_208_872_772
    assert count_parameters(m.spatial_blocks[0]) == 21_255_696
    sd = m.state_dict()
    assert sd["x_embedder.proj.weight"].shape == (1152, 4, 1, 2, 2)
    assert sd["final_layer.linear.weight"].shape == (32, 1152)
    assert sd["rope.freqs"].shape == (36,)
    assert "pos_embed.inv_freq" not in sd


def test_x_mask_false_frames_are_modulated_as_t0(model: STDiT3) -> None:
    inp = _inputs(b=1)
    x_mask = torch.tensor([[False, True, True]])
    # all-True mask == no mask
    torch.testing.assert_close(model(**inp, x_mask=torch.ones(1, 3, dtype=torch.bool)), model(**inp))
    # all-False mask == every frame at t = 0
    zero = dict(inp, timestep=torch.zeros(1))
    torch.testing.assert_close(model(**inp, x_mask=torch.zeros(1, 3, dtype=torch.bool)), model(**zero))
    # mixed mask differs from both
    mixed = model(**inp, x_mask=x_mask)
    assert not torch.allclose(mixed, model(**inp)) and not torch.allclose(mixed, model(**zero))


def test_padded_caption_tokens_are_ignored(model: STDiT3) -> None:
    inp = _inputs()
    out = model(**inp)
    inp["y"] = inp["y"].clone()
    inp["y"][:, 6:] = 1e3 * torch.randn(2, 10, 32)
    torch.testing.assert_close(model(**inp), out)
    # Open-Sora's (B, 1, L, C) layout is accepted
    torch.testing.assert_close(model(**dict(inp, y=inp["y"][:, None])), out)


def test_samples_do_not_mix_captions(model: STDiT3) -> None:
    inp = _inputs()
    out = model(**inp)
    inp["y"] = inp["y"].clone()
    inp["y"][1] = torch.randn(16, 32)
    out2 = model(**inp)
    torch.testing.assert_close(out2[0], out[0])
    assert not torch.allclose(out2[1], out[1])


def test_dropped_caption_uses_null_embedding(model: STDiT3) -> None:
    inp = _inputs()
    dropped = model(**inp, y_drop=torch.tensor([True, False]))
    null = dict(inp, y=inp["y"].clone())
    null["y"][0] = model.y_embedder.y_embedding[:16]
    torch.testing.assert_close(dropped, model(**null))
    torch.testing.assert_close(dropped[1], model(**inp)[1])
    assert model.null_caption(3, 16).shape == (3, 16, 32)


def test_temporal_attention_mixes_frames_spatial_order(model: STDiT3) -> None:
    inp = _inputs(b=1)
    out = model(**inp)
    inp["x"] = inp["x"].clone()
    inp["x"][:, :, 2] += 1.0
    out2 = model(**inp)
    assert not torch.allclose(out[:, :, 0], out2[:, :, 0]), "temporal blocks should propagate across frames"


def test_fresh_temporal_blocks_are_identity() -> None:
    torch.manual_seed(0)
    m = STDiT3(STDiTConfig.from_preset("tiny"))
    inp = _inputs(b=1)
    h = torch.randn(1, 3 * 12, 64)
    t_mlp = torch.randn(1, 6 * 64)
    out = m.temporal_blocks[0](
        h, m.y_embedder(inp["y"][:1], None), inp["y_mask"][:1], t_mlp, None, None, 3, 12, m.rope
    )
    torch.testing.assert_close(out, h)


def test_rope_is_interleaved_and_relative() -> None:
    rope = RotaryEmbedding(8)
    torch.testing.assert_close(rope.freqs, 10000 ** (-torch.arange(0, 8, 2).float() / 8))
    assert not rope.freqs.requires_grad
    x = torch.zeros(1, 1, 2, 8)
    x[..., 0] = 1.0  # first pair (x0, x1) = (1, 0) rotates by pos * freq0 = 1 rad at position 1
    r = rope.rotate(x)
    torch.testing.assert_close(r[0, 0, 1, :2], torch.tensor([math.cos(1.0), math.sin(1.0)]))
    # relative: the same q and k placed at every position give <R(q)_i, R(k)_j> depending on i - j only
    q, k = torch.randn(8).expand(1, 1, 5, 8), torch.randn(8).expand(1, 1, 5, 8)
    rq, rk = rope.rotate(q), rope.rotate(k)
    torch.testing.assert_close((rq[0, 0, 1] * rk[0, 0, 0]).sum(), (rq[0, 0, 4] * rk[0, 0, 3]).sum())


def test_position_embedding_layout() -> None:
    pe = PositionEmbedding2D(16)
    emb = pe(2, 3, scale=1.0, base_size=2, dtype=torch.float32)  # (1, 6, 16)
    omega = 1.0 / (10000 ** (torch.arange(0, 8, 2).float() / 8))
    # token (row 1, col 2): col coordinate 2 * (2/3), row coordinate 1 * (2/2)
    col, row = 2 * 2 / 3, 1.0
    want = torch.cat(
        [torch.sin(col * omega), torch.cos(col * omega), torch.sin(row * omega), torch.cos(row * omega)]
    )
    torch.testing.assert_close(emb[0, 1 * 3 + 2], want)


def test_timestep_embedding_is_cos_then_sin() -> None:
    e = timestep_embedding(torch.tensor([0.0]), 8)
    torch.testing.assert_close(e, torch.tensor([[1.0, 1, 1, 1, 0, 0, 0, 0]]))


def test_freezing_flags() -> None:
    m = STDiT3(STDiTConfig.from_preset("tiny", freeze_y_embedder=True))
    assert not any(p.requires_grad for p in m.y_embedder.parameters())
    m = STDiT3(STDiTConfig.from_preset("tiny", only_train_temporal=True))
    trainable = {n.split(".")[0] for n, p in m.named_parameters() if p.requires_grad}
    assert trainable == {"temporal_blocks"}


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="divisible"):
        STDiTConfig(hidden_size=30, num_heads=4)
    with pytest.raises(ValueError, match="unknown STDiT preset"):
        STDiTConfig.from_preset("huge")


def test_grad_checkpoint_gives_same_gradients() -> None:
    grads = []
    for ckpt in (False, True):
        torch.manual_seed(0)
        m = STDiT3(STDiTConfig.from_preset("tiny", depth=1, grad_checkpoint=ckpt)).train()
        m(**_inputs()).square().mean().backward()
        grads.append(m.spatial_blocks[0].attn.qkv.weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])


def test_fps_of_half_a_cfg_batch_is_tiled_like_open_sora(model: STDiT3) -> None:
    inp = _inputs(b=4)
    inp["fps"] = torch.tensor([30.0, 5.0])  # a CFG batch [cond; null] of 2 clips: Open-Sora repeats fps
    with torch.no_grad():
        tiled = model(**inp)
        full = model(**{**inp, "fps": torch.tensor([30.0, 5.0, 30.0, 5.0])})
        torch.testing.assert_close(tiled, full, rtol=0, atol=0)
        assert (full - model(**{**inp, "fps": torch.tensor([30.0, 30.0, 5.0, 5.0])})).abs().max() > 0
    with pytest.raises(ValueError, match="fps has 3 entries for a batch of 4"):
        model(**{**inp, "fps": torch.tensor([30.0, 5.0, 1.0])})
