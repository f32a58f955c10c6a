"""Text encoders: deterministic hashed encoder, masks, T5 fails clearly offline, embedding cache round-trip."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gevrm_cli.errors import DatasetFormatError, MissingPackageError, MissingWeightsError
from gevrm_cli.models.text import (
    CachedTextEncoder,
    HashTextConfig,
    HashTextEncoder,
    T5TextEncoder,
    TextEmbeddingCache,
    TextEncoder,
    hash_tokenize,
)

CFG = HashTextConfig(dim=32, max_length=8, vocab_size=64)


def test_hash_encoder_shapes_mask_and_determinism() -> None:
    enc = HashTextEncoder(CFG)
    assert isinstance(enc, TextEncoder)
    emb, mask = enc.encode(["open the drawer", "push the blue block left"])
    assert emb.shape == (2, 8, 32) and mask.shape == (2, 8) and mask.dtype == torch.bool
    assert mask.sum(1).tolist() == [4, 6]  # words + EOS
    assert (emb[~mask] == 0).all()
    emb2, _ = HashTextEncoder(CFG).encode(["open the drawer", "push the blue block left"])
    torch.testing.assert_close(emb, emb2, rtol=0, atol=0)  # same seed -> same table, fresh process or not


def test_hash_tokenizer_is_stable_and_order_sensitive() -> None:
    a = hash_tokenize("Open the drawer.", 1000, 10)
    assert a == hash_tokenize("open   the DRAWER.", 1000, 10)
    assert a[-1] == 1 and len(a) == 5 and all(2 <= i < 1000 for i in a[:-1])
    enc = HashTextEncoder(CFG)
    e1, _ = enc.encode(["lift red block"])
    e2, _ = enc.encode(["block red lift"])
    assert not torch.allclose(e1, e2)
    long, m = enc.encode(["w " * 50])
    assert m.sum() == 8 and long.shape[1] == 8  # truncated, EOS kept


def test_null_is_empty_prompt() -> None:
    enc = HashTextEncoder(CFG)
    emb, mask = enc.null(3)
    assert emb.shape == (3, 8, 32) and mask.sum(1).tolist() == [1, 1, 1]


def test_t5_requires_local_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(MissingWeightsError, match="t5-v1_1-xxl"):
        T5TextEncoder(tmp_path / "nope")
    (tmp_path / "config.json").write_text("{}")
    try:
        import transformers  # noqa: F401
    except ImportError:
        with pytest.raises(MissingPackageError, match="transformers"):
            T5TextEncoder(tmp_path)


def test_cache_roundtrip_and_lookup(tmp_path: Path) -> None:
    enc = HashTextEncoder(CFG)
    cache = TextEmbeddingCache()
    texts = ["open the drawer", "turn on the led", "open the drawer"]
    cache.add(enc, texts, batch_size=1)
    assert len(cache) == 2
    path = tmp_path / "text.safetensors"
    cache.save(path)
    loaded = TextEmbeddingCache.load(path)
    assert set(loaded.entries) == {"open the drawer", "turn on the led"}
    served = CachedTextEncoder(loaded)
    emb, mask = served.encode(["turn on the led", "open the drawer"])
    ref_emb, ref_mask = enc.encode(["turn on the led", "open the drawer"])
    torch.testing.assert_close(emb, ref_emb)
    assert torch.equal(mask, ref_mask)
    with pytest.raises(KeyError, match="not in the text cache"):
        served.encode(["stack the blocks"])
    with_fallback = CachedTextEncoder(loaded, fallback=enc)
    assert with_fallback.encode(["stack the blocks"])[0].shape == (1, 8, 32)
    assert "stack the blocks" in loaded


def test_cache_load_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetFormatError, match="not found"):
        TextEmbeddingCache.load(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(DatasetFormatError, match="bad.safetensors"):
        TextEmbeddingCache.load(bad)
