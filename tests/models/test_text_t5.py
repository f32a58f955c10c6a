"""T5 at inference: the published folder layout, its width checked against the text config, loaded lazily
on the configured device and dtype, and each instruction encoded once however many plans use it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevrm_cli.errors import ConfigError, DatasetFormatError
from gevrm_cli.models.planner import Planner, PlannerConfig, TextConfig, build_text_encoder
from gevrm_cli.models.stdit import STDiTConfig
from gevrm_cli.models.text import HashTextConfig, HashTextEncoder, TextEmbeddingCache, t5_checkpoint_width
from gevrm_cli.testing.t5 import T5_V1_1_XXL, FakeT5Encoder, t5_encoder_shapes, write_fake_t5

torch.set_num_threads(1)


def t5_text(path: Path, **kw) -> TextConfig:
    return TextConfig(kind="t5", t5_path=str(path), t5_dim=32, **kw)


def test_the_fake_folder_has_t5_v1_1_xxls_names_and_at_full_size_its_4_7b_parameters(tmp_path: Path) -> None:
    c = T5_V1_1_XXL
    full = t5_encoder_shapes(
        c["d_model"], c["num_layers"], c["num_heads"], c["d_kv"], c["d_ff"], c["vocab_size"]
    )
    assert len(full) == 24 * 9 + 3 and full["shared.weight"] == (32128, 4096)
    assert full["encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"] == (32, 64)
    assert full["encoder.block.23.layer.1.DenseReluDense.wi_1.weight"] == (10240, 4096)
    assert 4.7e9 < sum(int(np.prod(s)) for s in full.values()) < 4.8e9  # T5-XXL's encoder: 4.76 B
    assert t5_checkpoint_width(write_fake_t5(tmp_path / "t5", d_model=32)) == 32


def test_transformers_t5_encoder_takes_the_fake_folder_as_it_is(tmp_path: Path) -> None:
    transformers = pytest.importorskip("transformers")  # only where the [t5] extra is installed
    from safetensors.torch import load_file

    folder = write_fake_t5(tmp_path / "t5", d_model=32)

    model = transformers.T5EncoderModel(transformers.T5Config.from_pretrained(str(folder)))
    missing, unexpected = model.load_state_dict(load_file(str(folder / "model.safetensors")), strict=False)
    assert not unexpected and set(missing) <= {"encoder.embed_tokens.weight"}  # tied to shared.weight


def test_the_t5_width_is_checked_against_the_text_config_in_one_line(tmp_path: Path, fake_t5: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"text.t5_dim=4096: .* width 32 .*set text.t5_dim and stdit.caption"
    ):
        build_text_encoder(TextConfig(kind="t5", t5_path=str(fake_t5)))
    assert build_text_encoder(t5_text(fake_t5)).output_dim == 32
    broken = write_fake_t5(tmp_path / "broken", d_model=32, config_d_model=48)
    with pytest.raises(
        DatasetFormatError, match="shared.weight is \\[256, 32\\], config.json says d_model=48"
    ):
        t5_checkpoint_width(broken)
    assert TextConfig(kind="t5", t5_dim=1024).dim == 1024  # no longer a hard-coded 4096
    with pytest.raises(ValueError, match="caption_channels=4096 must equal the text dim 1024"):
        PlannerConfig(text=TextConfig(kind="t5", t5_dim=1024))


def test_t5_loads_on_first_use_on_the_configured_device_and_dtype(fake_t5: Path) -> None:
    enc = build_text_encoder(t5_text(fake_t5, device="cpu", dtype="bf16"))
    assert FakeT5Encoder.loads == 0  # checked, not loaded
    emb, mask = enc.encode(["open the drawer"])
    assert FakeT5Encoder.loads == 1 and enc.fallback._encoder.dtype == torch.bfloat16
    assert emb.shape == (1, 300, 32) and emb.dtype == torch.float32 and mask.sum() == 4
    auto = build_text_encoder(t5_text(fake_t5))  # auto: fp32 on a CPU machine
    auto.encode(["x"])
    assert (
        auto.fallback._encoder.device == torch.device("cpu") and auto.fallback._encoder.dtype == torch.float32
    )


def test_a_cache_holding_every_instruction_never_loads_t5_even_without_its_folder(
    tmp_path: Path, fake_t5: Path
) -> None:
    cache = TextEmbeddingCache()
    cache.add(FakeT5Encoder(fake_t5), ["open the drawer"])
    cache.save(tmp_path / "cache.safetensors")
    FakeT5Encoder.loads = 0
    gone = t5_text(tmp_path / "not-on-this-machine", cache_path=str(tmp_path / "cache.safetensors"))
    enc = build_text_encoder(gone)
    assert enc.encode(["open the drawer"])[0].shape == (1, 300, 32) and FakeT5Encoder.loads == 0
    with pytest.raises(Exception, match="t5-v1_1-xxl: weights not found"):
        enc.encode(["a new instruction"])  # only a miss needs the folder, and then it says so
    with pytest.raises(
        ConfigError, match="holds \\(300, 32\\) embeddings, the planner's text is \\(300, 64\\)"
    ):
        build_text_encoder(TextConfig(kind="t5", t5_dim=64, cache_path=str(tmp_path / "cache.safetensors")))


def test_each_instruction_is_encoded_once_across_plans(fake_t5: Path) -> None:
    torch.manual_seed(0)
    stdit = STDiTConfig.from_preset("tiny", caption_channels=32, model_max_length=300)
    planner = Planner(PlannerConfig.tiny(stdit=stdit, text=t5_text(fake_t5))).eval()
    obs = np.zeros((1, 1, 16, 16, 3), np.uint8)
    for instruction in ("open the drawer", "open the drawer", "lift the red block", "open the drawer"):
        planner.generate(obs, [instruction], num_frames=5, steps=1, cfg_scale=1.0)
    assert FakeT5Encoder.loads == 1 and FakeT5Encoder.encoded == ["open the drawer", "lift the red block"]


def test_the_cache_file_keeps_real_tokens_only_and_reads_full_row_files(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    enc = HashTextEncoder(HashTextConfig(dim=64, max_length=300))
    cache = TextEmbeddingCache()
    cache.add(enc, ["open the drawer", "turn on the led"])
    cache.save(tmp_path / "c.safetensors")
    assert (tmp_path / "c.safetensors").stat().st_size < 8 * 64 * 4 + 2 * 300 + 2000  # 8 tokens, not 600 rows
    back = TextEmbeddingCache.load(tmp_path / "c.safetensors")
    for t in cache.entries:
        torch.testing.assert_close(back.entries[t][0], cache.entries[t][0], rtol=0, atol=0)
        assert torch.equal(back.entries[t][1], cache.entries[t][1])
    e, m = cache.entries["open the drawer"]  # a file of the earlier layout (every row stored)
    meta = {"format": TextEmbeddingCache.FORMAT, "texts": '["open the drawer"]'}
    save_file({"emb/0": e, "mask/0": m.to(torch.uint8)}, str(tmp_path / "old.safetensors"), metadata=meta)
    torch.testing.assert_close(
        TextEmbeddingCache.load(tmp_path / "old.safetensors").entries["open the drawer"][0], e
    )
