"""A tiny T5 encoder folder in the published layout (DeepFloyd/t5-v1_1-xxl's ``T5EncoderModel``), made in code.

The real folder is ~19 GB and cannot be downloaded here; this one has the same config.json fields and
the same state-dict names (``shared.weight``, ``encoder.block.{i}.layer.0.SelfAttention.q.weight``, …)
at a small width, so loaders and width checks run against the layout they will meet. No tokenizer
files are written (they need sentencepiece); :class:`FakeT5Encoder` stands in for
``models.text.T5TextEncoder`` with a word-hash tokenizer over the file's own embedding table.

    folder = write_fake_t5(tmp_path / "t5", d_model=32)
    enc = FakeT5Encoder(folder, max_length=300)      # T5TextEncoder's signature
    emb, mask = enc.encode(["open the drawer"])      # (1, 300, 32), (1, 300)
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from pathlib import Path

import torch

T5_V1_1_XXL = {
    "architectures": ["T5EncoderModel"], "d_ff": 10240, "d_kv": 64, "d_model": 4096, "decoder_start_token_id": 0,
    "dropout_rate": 0.1, "eos_token_id": 1, "feed_forward_proj": "gated-gelu", "is_encoder_decoder": True,
    "layer_norm_epsilon": 1e-06, "model_type": "t5", "num_heads": 64, "num_layers": 24, "pad_token_id": 0,
    "relative_attention_num_buckets": 32, "tie_word_embeddings": False, "vocab_size": 32128,
}  # fmt: skip
"""config.json of DeepFloyd/t5-v1_1-xxl (the fields a T5EncoderModel reads)."""


def t5_encoder_shapes(d_model: int, num_layers: int, num_heads: int, d_kv: int, d_ff: int, vocab: int,
                      buckets: int = 32) -> dict[str, tuple[int, ...]]:  # fmt: skip
    """State-dict names and shapes of a T5 v1.1 ``T5EncoderModel`` (gated-GELU, relative bias in block 0)."""
    inner = num_heads * d_kv
    s: dict[str, tuple[int, ...]] = {"shared.weight": (vocab, d_model)}
    for i in range(num_layers):
        p = f"encoder.block.{i}.layer."
        for m in "qkv":
            s[f"{p}0.SelfAttention.{m}.weight"] = (inner, d_model)
        s[f"{p}0.SelfAttention.o.weight"] = (d_model, inner)
        if i == 0:
            s[f"{p}0.SelfAttention.relative_attention_bias.weight"] = (buckets, num_heads)
        s[f"{p}0.layer_norm.weight"] = (d_model,)
        s[f"{p}1.DenseReluDense.wi_0.weight"] = (d_ff, d_model)
        s[f"{p}1.DenseReluDense.wi_1.weight"] = (d_ff, d_model)
        s[f"{p}1.DenseReluDense.wo.weight"] = (d_model, d_ff)
        s[f"{p}1.layer_norm.weight"] = (d_model,)
    s["encoder.final_layer_norm.weight"] = (d_model,)
    return s


def write_fake_t5(
    folder: str | Path,
    d_model: int = 32,
    num_layers: int = 2,
    num_heads: int = 4,
    d_kv: int = 8,
    d_ff: int = 64,
    vocab_size: int = 256,
    seed: int = 0,
    config_d_model: int | None = None,
) -> Path:
    """Write config.json + model.safetensors of a small random T5 encoder; returns the folder.
    ``config_d_model`` writes another width into config.json than the weights have (a broken folder)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(seed)
    shapes = t5_encoder_shapes(d_model, num_layers, num_heads, d_kv, d_ff, vocab_size)
    tensors = {
        k: (torch.ones(v) if k.endswith("layer_norm.weight") else torch.randn(v, generator=g) * 0.5)
        for k, v in shapes.items()
    }
    save_file(tensors, str(folder / "model.safetensors"), metadata={"format": "pt"})
    config = {**T5_V1_1_XXL, "d_model": config_d_model or d_model, "d_ff": d_ff, "d_kv": d_kv}
    config |= {"num_heads": num_heads, "num_layers": num_layers, "vocab_size": vocab_size}
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    return folder


_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


class FakeT5Encoder:
    """``T5TextEncoder``'s interface on a :func:`write_fake_t5` folder: hashed word ids (EOS = 1, pad = 0)
    looked up in its ``shared.weight`` and RMS-normed with ``encoder.final_layer_norm.weight``.
    ``FakeT5Encoder.loads`` and ``.encoded`` count instances and encoded texts (tests assert on them)."""

    loads = 0
    encoded: list[str] = []

    def __init__(
        self,
        path: str | Path,
        max_length: int = 300,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        from safetensors.torch import load_file

        weights = load_file(str(Path(path) / "model.safetensors"))
        self.table = weights["shared.weight"].to(device, dtype)
        self.norm = weights["encoder.final_layer_norm.weight"].to(device, dtype)
        self.device, self.dtype, self.model_max_length = torch.device(device), dtype, max_length
        self.output_dim = int(self.table.shape[1])
        type(self).loads += 1

    def _ids(self, text: str) -> list[int]:
        vocab = self.table.shape[0]
        words = _WORD.findall(text.lower())[: self.model_max_length - 1]
        digest = (hashlib.blake2b(w.encode(), digest_size=8).digest() for w in words)
        return [2 + int.from_bytes(d, "little") % (vocab - 2) for d in digest] + [1]

    @torch.no_grad()
    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.zeros(len(texts), self.model_max_length, dtype=torch.long, device=self.device)
        for i, t in enumerate(texts):
            tok = self._ids(t)
            ids[i, : len(tok)] = torch.tensor(tok, device=self.device)
        type(self).encoded.extend(texts)
        h = self.table[ids]
        h = h * torch.rsqrt(h.float().pow(2).mean(-1, keepdim=True) + 1e-6).to(h.dtype) * self.norm
        return h, ids != 0

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode([""] * n)


__all__ = ["T5_V1_1_XXL", "FakeT5Encoder", "t5_encoder_shapes", "write_fake_t5"]
