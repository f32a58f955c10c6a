"""Open-Sora v1.2 checkpoint loading: published key names/shapes (written out here from opensora.md
§1.9/§2.1/§2.3, independently of our modules), checked loads, and clear mismatch errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gevrm_cli.errors import MissingWeightsError
from gevrm_cli.models.checkpoints_opensora import (
    CheckpointMismatchError,
    load_checked,
    load_opensora_stdit3,
    load_opensora_vae,
    map_opensora_stdit3_keys,
    map_opensora_vae_keys,
    stdit_config_from_opensora,
)
from gevrm_cli.models.stdit import STDiT3, STDiTConfig
from gevrm_cli.models.vae2d import VAE2DConfig
from gevrm_cli.models.vae3d import TemporalVAEConfig, VideoAutoencoder, VideoVAEConfig

torch.set_num_threads(1)
Shapes = dict[str, tuple[int, ...]]


def published_stdit3(depth: int, d: int, heads: int, cap: int, length: int, c_in: int = 4) -> Shapes:
    """STDiT3 state-dict names and shapes as released (pred_sigma: 2·c_in outputs, patch (1, 2, 2))."""
    hd = d // heads
    s: Shapes = {"x_embedder.proj.weight": (d, c_in, 1, 2, 2), "x_embedder.proj.bias": (d,)}
    for emb in ("t_embedder", "fps_embedder"):
        s |= {
            f"{emb}.mlp.0.weight": (d, 256),
            f"{emb}.mlp.0.bias": (d,),
            f"{emb}.mlp.2.weight": (d, d),
            f"{emb}.mlp.2.bias": (d,),
        }
    s |= {"t_block.1.weight": (6 * d, d), "t_block.1.bias": (6 * d,), "rope.freqs": (hd // 2,)}
    s |= {"y_embedder.y_embedding": (length, cap), "y_embedder.y_proj.fc1.weight": (d, cap), "y_embedder.y_proj.fc1.bias": (d,),
          "y_embedder.y_proj.fc2.weight": (d, d), "y_embedder.y_proj.fc2.bias": (d,)}  # fmt: skip
    for kind in ("spatial_blocks", "temporal_blocks"):
        for i in range(depth):
            p = f"{kind}.{i}."
            s |= {p + "scale_shift_table": (6, d), p + "attn.qkv.weight": (3 * d, d), p + "attn.qkv.bias": (3 * d,),
                  p + "attn.q_norm.weight": (hd,), p + "attn.k_norm.weight": (hd,), p + "attn.proj.weight": (d, d),
                  p + "attn.proj.bias": (d,), p + "cross_attn.q_linear.weight": (d, d), p + "cross_attn.q_linear.bias": (d,),
                  p + "cross_attn.kv_linear.weight": (2 * d, d), p + "cross_attn.kv_linear.bias": (2 * d,),
                  p + "cross_attn.proj.weight": (d, d), p + "cross_attn.proj.bias": (d,), p + "mlp.fc1.weight": (4 * d, d),
                  p + "mlp.fc1.bias": (4 * d,), p + "mlp.fc2.weight": (d, 4 * d), p + "mlp.fc2.bias": (d,)}  # fmt: skip
    s |= {"final_layer.scale_shift_table": (2, d), "final_layer.linear.weight": (4 * 2 * c_in, d),
          "final_layer.linear.bias": (4 * 2 * c_in,)}  # fmt: skip
    return s


def _conv2(p: str, cout: int, cin: int, k: int) -> Shapes:
    return {p + ".weight": (cout, cin, k, k), p + ".bias": (cout,)}


def _norm(p: str, c: int) -> Shapes:
    return {p + ".weight": (c,), p + ".bias": (c,)}


def _resnet2d(p: str, cin: int, cout: int) -> Shapes:
    s = (
        _norm(p + ".norm1", cin)
        | _conv2(p + ".conv1", cout, cin, 3)
        | _norm(p + ".norm2", cout)
        | _conv2(p + ".conv2", cout, cout, 3)
    )
    return s | (_conv2(p + ".conv_shortcut", cout, cin, 1) if cin != cout else {})


def _mid2d(p: str, c: int) -> Shapes:
    s = (
        _resnet2d(p + ".resnets.0", c, c)
        | _resnet2d(p + ".resnets.1", c, c)
        | _norm(p + ".attentions.0.group_norm", c)
    )
    for n in ("to_q", "to_k", "to_v", "to_out.0"):
        s |= {f"{p}.attentions.0.{n}.weight": (c, c), f"{p}.attentions.0.{n}.bias": (c,)}
    return s


def published_autoencoder_kl(ch: tuple[int, ...], layers: int, prefix: str = "spatial_vae.module.") -> Shapes:
    """diffusers AutoencoderKL names (3 in/out channels, 4 latent channels)."""
    s = _conv2("encoder.conv_in", ch[0], 3, 3)
    prev = ch[0]
    for i, c in enumerate(ch):
        for j in range(layers):
            s |= _resnet2d(f"encoder.down_blocks.{i}.resnets.{j}", prev if j == 0 else c, c)
        prev = c
        if i < len(ch) - 1:
            s |= _conv2(f"encoder.down_blocks.{i}.downsamplers.0.conv", c, c, 3)
    s |= (
        _mid2d("encoder.mid_block", ch[-1])
        | _norm("encoder.conv_norm_out", ch[-1])
        | _conv2("encoder.conv_out", 8, ch[-1], 3)
    )
    s |= _conv2("quant_conv", 8, 8, 1) | _conv2("post_quant_conv", 4, 4, 1)
    rev = tuple(reversed(ch))
    s |= _conv2("decoder.conv_in", rev[0], 4, 3) | _mid2d("decoder.mid_block", rev[0])
    prev = rev[0]
    for i, c in enumerate(rev):
        for j in range(layers + 1):
            s |= _resnet2d(f"decoder.up_blocks.{i}.resnets.{j}", prev if j == 0 else c, c)
        prev = c
        if i < len(rev) - 1:
            s |= _conv2(f"decoder.up_blocks.{i}.upsamplers.0.conv", c, c, 3)
    s |= _norm("decoder.conv_norm_out", ch[0]) | _conv2("decoder.conv_out", 3, ch[0], 3)
    return {prefix + k: v for k, v in s.items()}


def _c3(p: str, cout: int, cin: int, k: int, bias: bool = True) -> Shapes:
    return {p + ".conv.weight": (cout, cin, k, k, k)} | ({p + ".conv.bias": (cout,)} if bias else {})


def _res3(p: str, cin: int, cout: int) -> Shapes:
    s = (
        _norm(p + ".norm1", cin)
        | _c3(p + ".conv1", cout, cin, 3, False)
        | _norm(p + ".norm2", cout)
        | _c3(p + ".conv2", cout, cout, 3, False)
    )
    return s | (_c3(p + ".conv3", cout, cin, 1, False) if cin != cout else {})


def published_temporal_vae(f: int, nres: int, mult: tuple[int, ...] = (1, 2, 2, 4)) -> Shapes:
    """``temporal_vae.*`` of VAE_Temporal_SD (temporal_downsample (False, True, True))."""
    e = "temporal_vae.encoder."
    s = _c3(e + "conv_in", f, 4, 3, False)
    prev = f
    for i, m in enumerate(mult):
        for j in range(nres):
            s |= _res3(f"{e}block_res_blocks.{i}.{j}", prev if j == 0 else f * m, f * m)
        prev = f * m
        if i in (1, 2):
            s |= _c3(f"{e}conv_blocks.{i}", prev, prev, 3)
    for j in range(nres):
        s |= _res3(f"{e}res_blocks.{j}", prev, prev)
    s |= _norm(e + "norm1", prev) | _c3(e + "conv2", 8, prev, 1)
    s |= _c3("temporal_vae.quant_conv", 8, 8, 1) | _c3("temporal_vae.post_quant_conv", 4, 4, 1)
    dd = "temporal_vae.decoder."
    prev = f * mult[-1]
    s |= _c3(dd + "conv1", prev, 4, 3)
    for j in range(nres):
        s |= _res3(f"{dd}res_blocks.{j}", prev, prev)
    for i in reversed(range(len(mult))):
        for j in range(nres):
            s |= _res3(f"{dd}block_res_blocks.{i}.{j}", prev if j == 0 else f * mult[i], f * mult[i])
        prev = f * mult[i]
        if i in (2, 3):
            s |= _c3(f"{dd}conv_blocks.{i - 1}", 2 * prev, prev, 3)
    return s | _norm(dd + "norm1", prev) | _c3(dd + "conv_out", 4, prev, 3)


def published_vae(ch: tuple[int, ...], layers: int, f: int, nres: int) -> Shapes:
    return (
        published_autoencoder_kl(ch, layers)
        | published_temporal_vae(f, nres)
        | {"scale": (1, 4, 1, 1, 1), "shift": (1, 4, 1, 1, 1)}
    )


def _random(shapes: Shapes, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v, generator=g) * 0.1 for k, v in shapes.items()}


def _shapes(model: torch.nn.Module) -> Shapes:
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


TINY_VAE = dict(ch=(8, 8, 16, 16), layers=1, f=8, nres=1)


def _tiny_vae() -> VideoAutoencoder:
    cfg = VideoVAEConfig(
        spatial=VAE2DConfig(block_out_channels=TINY_VAE["ch"], layers_per_block=1, norm_num_groups=4),
        temporal=TemporalVAEConfig(filters=8, num_res_blocks=1, num_groups=4, causal_norm=False),
    )
    return VideoAutoencoder(cfg).eval()


# ------------------------------------------------------------------------------------------ full size


def test_published_stdit3_shapes_equal_ours_at_full_size() -> None:
    pub = published_stdit3(28, 1152, 16, 4096, 300)
    assert sum(torch.Size(s).numel() for s in pub.values()) == 1_208_872_772  # ≈ 1.209 B, opensora.md §1.1
    with torch.device("meta"):
        ours = _shapes(STDiT3(STDiTConfig.from_preset("XL/2")))
    assert ours == pub


def test_published_vae_shapes_equal_ours_at_full_size() -> None:
    pub = published_vae((128, 256, 512, 512), 2, 128, 4)
    n = sum(torch.Size(s).numel() for k, s in pub.items() if k not in ("scale", "shift"))
    assert abs(n / 1e6 - 393.3) < 0.2  # 83.7 M + 309.7 M (opensora.md §2.1)
    with torch.device("meta"):
        ours = _shapes(VideoAutoencoder(VideoVAEConfig.opensora_v1_2()))
    assert ours == pub


# ------------------------------------------------------------------------------------------ tiny loads


def test_tiny_stdit3_loads_published_names_and_matches_direct_load(tmp_path: Path) -> None:
    sd = _random(published_stdit3(2, 64, 4, 32, 16))
    path = tmp_path / "model.safetensors"
    save_file(sd, str(path))
    a, b = STDiT3(STDiTConfig.from_preset("tiny")), STDiT3(STDiTConfig.from_preset("tiny"))
    report = load_opensora_stdit3(a, tmp_path)  # folder holding model.safetensors
    assert report.loaded == len(sd) and not report.fresh and not report.ignored
    b.load_state_dict(sd, strict=True)
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(1, 4, 2, 4, 4, generator=g), torch.randn(1, 16, 32, generator=g)
    kw = dict(timestep=torch.tensor([300.0]), y=y, y_mask=torch.ones(1, 16), fps=torch.tensor([30.0]),
              x_mask=torch.tensor([[False, True]]))  # fmt: skip
    with torch.no_grad():
        torch.testing.assert_close(a.eval()(x, **kw), b.eval()(x, **kw), rtol=0, atol=0)
        assert a(x, **kw).abs().sum() > 0


def test_tiny_vae_loads_published_names_and_matches_direct_load() -> None:
    sd = _random(published_vae(**TINY_VAE), seed=1)
    sd["scale"] = torch.tensor([3.85, 2.32, 2.33, 3.06]).view(1, 4, 1, 1, 1)
    a, b = _tiny_vae(), _tiny_vae()
    report = load_opensora_vae(a, sd)
    assert report.loaded == len(sd)
    b.load_state_dict(sd, strict=True)
    x = torch.rand(1, 3, 5, 16, 16) * 2 - 1
    with torch.no_grad():
        za, zb = a.encode(x, sample=False), b.encode(x, sample=False)
        torch.testing.assert_close(za, zb, rtol=0, atol=0)
        torch.testing.assert_close(a.decode(za, 5), b.decode(zb, 5), rtol=0, atol=0)


def test_old_diffusers_attention_names_are_mapped() -> None:
    sd = _random(published_vae(**TINY_VAE))
    old = {}
    for k, v in sd.items():
        k2 = (
            k.replace(".to_q.", ".query.")
            .replace(".to_k.", ".key.")
            .replace(".to_v.", ".value.")
            .replace(".to_out.0.", ".proj_attn.")
        )
        old["module." + k2] = (
            v[:, :, None, None] if ("attentions" in k and k.endswith("weight") and v.ndim == 2) else v
        )
    mapped = map_opensora_vae_keys(old)
    assert set(mapped) == set(sd)
    torch.testing.assert_close(mapped["spatial_vae.module.encoder.mid_block.attentions.0.to_q.weight"],
                               sd["spatial_vae.module.encoder.mid_block.attentions.0.to_q.weight"])  # fmt: skip


def test_pixart_names_and_pos_embed() -> None:
    sd = {
        "blocks.0.attn.qkv.weight": torch.zeros(1),
        "pos_embed": torch.zeros(1),
        "_orig_mod.t_block.1.bias": torch.zeros(1),
    }
    assert set(map_opensora_stdit3_keys(sd)) == {"spatial_blocks.0.attn.qkv.weight", "t_block.1.bias"}


# ------------------------------------------------------------------------------------------ errors


def test_missing_unexpected_and_shape_errors_list_the_keys() -> None:
    model = STDiT3(STDiTConfig.from_preset("tiny"))
    sd = _random(published_stdit3(2, 64, 4, 32, 16))
    del sd["temporal_blocks.1.mlp.fc2.bias"]
    sd["spatial_blocks.7.attn.qkv.weight"] = torch.zeros(3)
    sd["final_layer.linear.weight"] = torch.zeros(16, 64)  # pred_sigma=False checkpoint
    with pytest.raises(CheckpointMismatchError) as e:
        load_checked(model, sd, source="ckpt.safetensors")
    msg = str(e.value)
    assert msg.startswith("ckpt.safetensors: ") and "\n" not in msg
    assert "1 missing key(s): temporal_blocks.1.mlp.fc2.bias" in msg
    assert "1 unexpected key(s): spatial_blocks.7.attn.qkv.weight" in msg
    assert "final_layer.linear.weight (checkpoint [16, 64] vs model [32, 64])" in msg


def test_allow_partial_keeps_named_prefixes_fresh() -> None:
    """Load XL-named weights whose caption width differs (stand-in text encoder): y_embedder stays fresh."""
    model = STDiT3(STDiTConfig.from_preset("tiny"))
    sd = _random(published_stdit3(2, 64, 4, 4096, 300))
    before = model.y_embedder.y_proj.fc1.weight.clone()
    with pytest.raises(CheckpointMismatchError, match="allow_partial"):
        load_checked(model, sd)
    report = load_checked(model, sd, allow_partial=("y_embedder.",))
    assert set(report.fresh) == {"y_embedder.y_embedding", "y_embedder.y_proj.fc1.weight"}
    torch.testing.assert_close(model.y_embedder.y_proj.fc1.weight, before)
    torch.testing.assert_close(model.t_block[1].weight, sd["t_block.1.weight"])


def test_missing_file_names_the_download(tmp_path: Path) -> None:
    with pytest.raises(MissingWeightsError, match="hpcai-tech/OpenSora-STDiT-v3"):
        load_opensora_stdit3(STDiT3(STDiTConfig.from_preset("tiny")), tmp_path / "absent")


def test_config_from_hub_json() -> None:
    cfg = stdit_config_from_opensora(
        {"model_type": "STDiT3", "hidden_size": 1152, "depth": 28, "num_heads": 16, "patch_size": [1, 2, 2],
         "caption_channels": 4096, "model_max_length": 300, "enable_flash_attn": True}, depth=2,
    )  # fmt: skip
    assert (cfg.hidden_size, cfg.depth, cfg.patch_size, cfg.pred_sigma) == (1152, 2, (1, 2, 2), True)


def test_default_config_is_open_sora_equal() -> None:
    """Released weights into the *default* config compute Open-Sora's chunk-wide GroupNorm numbers."""
    from gevrm_cli.models.planner import PlannerConfig
    from gevrm_cli.models.vae3d import GroupNorm3d

    assert VideoVAEConfig() == VideoVAEConfig.opensora_v1_2() and not PlannerConfig().vae.temporal.causal_norm
    assert VideoVAEConfig.tiny().temporal.causal_norm  # the from-scratch CPU model stays exactly causal
    sd = _random(published_vae(**TINY_VAE), seed=2)
    sd["scale"] = torch.tensor([3.85, 2.32, 2.33, 3.06]).view(1, 4, 1, 1, 1)
    spatial = VAE2DConfig(block_out_channels=TINY_VAE["ch"], layers_per_block=1, norm_num_groups=4)
    default = VideoAutoencoder(
        VideoVAEConfig(spatial=spatial, temporal=TemporalVAEConfig(filters=8, num_res_blocks=1, num_groups=4))
    ).eval()
    assert load_opensora_vae(default, sd).loaded == len(sd)
    # Open-Sora's temporal VAE: plain nn.GroupNorm over the whole (B, C, T, H, W) chunk.
    upstream = VideoAutoencoder(default.cfg).eval()
    upstream.load_state_dict(default.state_dict())
    for name, mod in list(upstream.named_modules()):
        if isinstance(mod, GroupNorm3d):
            gn = torch.nn.GroupNorm(mod.num_groups, mod.num_channels)
            gn.load_state_dict(mod.state_dict())
            parent, _, leaf = name.rpartition(".")
            setattr(upstream.get_submodule(parent), leaf, gn)
    causal = VideoAutoencoder(
        VideoVAEConfig.tiny(spatial=spatial, shift=default.cfg.shift, scale=default.cfg.scale)
    ).eval()
    causal.load_state_dict(default.state_dict())
    x = torch.rand(1, 3, 9, 16, 16) * 2 - 1
    with torch.no_grad():
        z, z_up = default.encode(x, sample=False), upstream.encode(x, sample=False)
        torch.testing.assert_close(z, z_up, rtol=0, atol=0)
        torch.testing.assert_close(default.decode(z, 9), upstream.decode(z, 9), rtol=0, atol=0)
        assert (causal.encode(x, sample=False) - z).abs().max() > 1e-3  # per-frame statistics: other numbers


# ------------------------------------------------------------------------------------------ train planner


def test_train_planner_starts_from_released_weights_strictly(tmp_path: Path, caplog) -> None:
    import logging

    from gevrm_cli.config import load_config
    from gevrm_cli.errors import ConfigError
    from gevrm_cli.train.planner import PlannerTrainConfig, build_planner

    stdit, vae = tmp_path / "stdit", tmp_path / "vae.safetensors"
    stdit.mkdir()
    sd_stdit = _random(published_stdit3(2, 64, 4, 32, 16), seed=2)  # the embedded recipe's STDiT3, caption 32
    save_file(sd_stdit, str(stdit / "model.safetensors"))
    sd_vae = _random(published_vae(**TINY_VAE), seed=3)
    save_file(sd_vae, str(vae))
    recipe = "recipes/minicalvin/planner.yaml"
    sets = [f"model.stdit_init={stdit}", f"model.vae_init={vae}", "planner.vae.temporal.causal_norm=false"]
    cfg = load_config(PlannerTrainConfig, recipe, sets, data="x.h5")
    with caplog.at_level(logging.INFO, logger="gevrm_cli.train.planner"):
        planner = build_planner(cfg, fps=30.0)
    ours = planner.stdit.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in map_opensora_stdit3_keys(sd_stdit).items())
    assert all(torch.equal(planner.vae.state_dict()[k], v) for k, v in sd_vae.items())
    rec = planner.loaded["stdit_init"]
    assert rec["path"].endswith("stdit/model.safetensors") and len(rec["sha256"]) == 64 and rec["fresh"] == []
    assert planner.loaded["vae_init"]["tensors"] == len(sd_vae)
    assert "loaded" in caplog.text and str(vae) in caplog.text

    # another caption width (T5 is 4096, here 48): refused, unless y_embedder is listed as allowed fresh
    wide = _random(published_stdit3(2, 64, 4, 48, 16), seed=4)
    save_file(wide, str(stdit / "model.safetensors"))
    with pytest.raises(CheckpointMismatchError, match="y_embedder.y_proj.fc1.weight"):
        build_planner(cfg, fps=30.0)
    cfg2 = load_config(
        PlannerTrainConfig, recipe, [*sets, "model.stdit_allow_fresh=[y_embedder.]"], data="x.h5"
    )
    rec = build_planner(cfg2, fps=30.0).loaded["stdit_init"]
    assert rec["fresh"] == ["y_embedder.y_embedding", "y_embedder.y_proj.fc1.weight"]
    with pytest.raises(ConfigError, match="cannot be combined with --vae"):
        load_config(PlannerTrainConfig, recipe, sets, data="x.h5", vae="runs/vae")
