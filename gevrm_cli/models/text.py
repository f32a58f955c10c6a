"""Text encoders for the planner behind one interface, plus an instruction-embedding cache.

GEVRM paper §4.1: the DiT "integrates a frozen T5 encoder to process language instructions".
Open-Sora v1.2 uses T5-v1.1-XXL (d_model 4096, 300 tokens, docs/opensora.md §6). Interface:

    emb, mask = encoder.encode(["open the drawer"])   # (B, L, D) float, (B, L) bool (True = token)
    emb, mask = encoder.null(n)                       # the encoder's empty prompt, (n, L, D)

* :class:`T5TextEncoder` loads ``transformers`` lazily and ONLY from a local checkpoint folder.
* :class:`HashTextEncoder` needs no download: a word tokenizer hashing into a fixed, seeded
  embedding table (plus a fixed sinusoid per position), deterministic across runs and machines.
  It is for the embedded benchmark and tests; with it the caption projection must be trained
  (``freeze_y_embedder=False``) because Open-Sora's projection expects real T5 statistics.
* :class:`TextEmbeddingCache` stores ``text -> (emb, mask)`` as a dict of arrays in one safetensors
  file (CALVIN has a fixed instruction set, so T5 runs once); :class:`CachedTextEncoder` serves it.

Note: for CFG the planner uses STDiT3's learned null caption (``model.null_caption``), as upstream
does; ``encoder.null`` is the encoder-side empty prompt for callers that want one.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from gevrm_cli.errors import DatasetFormatError, MissingWeightsError, require_package

T5_XXL_URL = "https://huggingface.co/DeepFloyd/t5-v1_1-xxl"
TEXT_CACHE_FILE = "text_cache.safetensors"
"""The instruction-embedding cache `gevrm train planner` writes into its run folder (and evaluation reads)."""


@runtime_checkable
class TextEncoder(Protocol):
    output_dim: int
    model_max_length: int

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]: ...

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]: ...


# ---------------------------------------------------------------------------------------- built-in


@dataclass
class HashTextConfig:
    """The download-free encoder: hashed word ids into a seeded table."""

    dim: int = 4096
    """Output width (4096 keeps Open-Sora's caption_channels)."""
    max_length: int = 300
    """Tokens per caption after padding/truncation (EOS included)."""
    vocab_size: int = 8192
    """Hash buckets (ids 0 = pad and 1 = eos are reserved)."""
    seed: int = 0
    """Seed of the embedding table."""

    def __post_init__(self) -> None:
        if self.dim < 2 or self.max_length < 1 or self.vocab_size < 3:
            raise ValueError(
                f"HashTextConfig: dim={self.dim}, max_length={self.max_length}, vocab_size={self.vocab_size}"
            )


_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


def hash_tokenize(text: str, vocab_size: int, max_length: int) -> list[int]:
    """Lower-case word/punctuation tokens -> stable blake2b bucket ids in [2, vocab), then EOS (1)."""
    ids = []
    for word in _WORD.findall(text.lower()):
        h = int.from_bytes(hashlib.blake2b(word.encode("utf-8"), digest_size=8).digest(), "little")
        ids.append(2 + h % (vocab_size - 2))
    return [*ids[: max_length - 1], 1]  # EOS always present, like T5's tokenizer


class HashTextEncoder:
    """Deterministic stand-in for T5: (B, L, D) embeddings of hashed tokens, zeros at padding.

    A plain object like every text encoder here, not an ``nn.Module``: it has nothing to train,
    its tables are rebuilt from the seed (checkpoints never carry them), and the planner holds
    its encoder as an ordinary attribute (``models.planner.Planner``).
    """

    def __init__(self, cfg: HashTextConfig | None = None) -> None:
        self.cfg = cfg or HashTextConfig()
        self.output_dim, self.model_max_length = self.cfg.dim, self.cfg.max_length
        g = torch.Generator().manual_seed(self.cfg.seed)
        table = torch.randn(self.cfg.vocab_size, self.cfg.dim, generator=g) / math.sqrt(self.cfg.dim)
        pos = torch.arange(self.cfg.max_length, dtype=torch.float32)[:, None]
        freq = torch.exp(
            -math.log(10000.0) * torch.arange(0, self.cfg.dim, 2, dtype=torch.float32) / self.cfg.dim
        )
        pe = torch.zeros(self.cfg.max_length, self.cfg.dim)
        pe[:, 0::2] = torch.sin(pos * freq)
        pe[:, 1::2] = torch.cos(pos * freq)[:, : pe[:, 1::2].shape[1]]
        self.table = table  # (vocab, D)
        self.pos = pe * (0.1 / math.sqrt(self.cfg.dim))  # (L, D)

    def tokenize(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.zeros(len(texts), self.cfg.max_length, dtype=torch.long)
        for i, t in enumerate(texts):
            tok = hash_tokenize(t, self.cfg.vocab_size, self.cfg.max_length)
            ids[i, : len(tok)] = torch.tensor(tok)
        return ids, ids != 0

    @torch.no_grad()
    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(texts, str):
            texts = [texts]
        ids, mask = self.tokenize(texts)
        ids, mask = ids.to(self.table.device), mask.to(self.table.device)
        emb = (self.table[ids] + self.pos[None]) * mask[..., None]
        return emb, mask

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode([""] * n)


# ---------------------------------------------------------------------------------------- T5


class T5TextEncoder:
    """HF ``T5EncoderModel`` from a LOCAL folder (never downloads). Padded to ``max_length`` tokens."""

    def __init__(
        self,
        path: str | Path,
        max_length: int = 300,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        path = Path(path)
        if not (path / "config.json").is_file():
            raise MissingWeightsError("t5-v1_1-xxl", searched=[str(path)], url=T5_XXL_URL)
        transformers = require_package("transformers")
        self.tokenizer = transformers.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        self.model = transformers.T5EncoderModel.from_pretrained(
            str(path), local_files_only=True, torch_dtype=dtype
        )
        self.model.to(device).eval().requires_grad_(False)
        self.device, self.model_max_length = torch.device(device), max_length
        self.output_dim = int(self.model.config.d_model)

    @torch.no_grad()
    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        tok = self.tokenizer(
            list(texts),
            max_length=self.model_max_length,
            padding="max_length",
            truncation=True,
            add_special_tokens=True,
            return_tensors="pt",
        )
        ids, mask = tok.input_ids.to(self.device), tok.attention_mask.to(self.device)
        emb = self.model(input_ids=ids, attention_mask=mask).last_hidden_state
        return emb, mask.bool()

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode([""] * n)


def t5_checkpoint_width(path: str | Path) -> int:
    """The feature width (``d_model``) of a local T5 folder, from its config.json and, where the weights
    are safetensors, the shape of ``shared.weight`` (vocab, d_model) in their header (nothing is loaded)."""
    path = Path(path)
    config = path / "config.json"
    if not config.is_file():
        raise MissingWeightsError("t5-v1_1-xxl", searched=[str(path)], url=T5_XXL_URL)
    try:
        width = int(json.loads(config.read_text())["d_model"])
    except (ValueError, KeyError, TypeError) as e:
        raise DatasetFormatError(config, f"not a T5 config (no integer d_model: {e})") from None
    weights = _t5_weights_holding(path, "shared.weight")
    if weights is not None:
        from safetensors import safe_open

        with safe_open(str(weights), framework="pt") as f:
            shape = list(f.get_slice("shared.weight").get_shape())
        if len(shape) != 2 or shape[1] != width:
            raise DatasetFormatError(weights, f"shared.weight is {shape}, config.json says d_model={width}")
    return width


def _t5_weights_holding(path: Path, key: str) -> Path | None:
    """The safetensors file of a T5 folder that holds ``key`` (single file or sharded index), if any."""
    single = path / "model.safetensors"
    if single.is_file():
        return single
    index = path / "model.safetensors.index.json"
    if index.is_file():
        shard = json.loads(index.read_text()).get("weight_map", {}).get(key)
        return path / shard if shard and (path / shard).is_file() else None
    return None


class LazyTextEncoder:
    """An encoder built on its first ``encode``: behind a cache it is never built when every instruction
    is cached (T5-XXL is ~19 GB in fp32, 9.5 GB in bf16, and takes minutes to load)."""

    def __init__(self, build: Callable[[], TextEncoder], output_dim: int, model_max_length: int) -> None:
        self._build, self._encoder = build, None
        self.output_dim, self.model_max_length = output_dim, model_max_length

    @property
    def built(self) -> bool:
        return self._encoder is not None

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if self._encoder is None:
            self._encoder = self._build()
        return self._encoder.encode(texts)

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode([""] * n)


# ---------------------------------------------------------------------------------------- cache


class TextEmbeddingCache:
    """``text -> (emb (L, D), mask (L,))``; saved as safetensors ``emb/i``, ``mask/i`` + texts in metadata.

    The file keeps only the rows of real tokens (``layout: tokens``; padded rows load as zeros): the
    planner's cross-attention masks padded keys out, and a 300 × 4096 fp32 T5 row block is 4.9 MB per
    instruction where CALVIN's ~15 tokens take 0.25 MB. Files that stored every row still load.
    """

    FORMAT = "gevrm-text-cache"

    def __init__(self, entries: dict[str, tuple[torch.Tensor, torch.Tensor]] | None = None) -> None:
        self.entries: dict[str, tuple[torch.Tensor, torch.Tensor]] = dict(entries or {})

    def __contains__(self, text: str) -> bool:
        return text in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, encoder: TextEncoder, texts: Sequence[str], batch_size: int = 16) -> None:
        """Encode the texts not cached yet."""
        todo = list(dict.fromkeys(t for t in texts if t not in self.entries))
        for i in range(0, len(todo), batch_size):
            chunk = todo[i : i + batch_size]
            emb, mask = encoder.encode(chunk)
            for t, e, m in zip(chunk, emb.cpu(), mask.cpu()):
                self.entries[t] = (e.float().contiguous(), m.bool().contiguous())

    def lookup(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [t for t in texts if t not in self.entries]
        if missing:
            raise KeyError(f"{len(missing)} instruction(s) not in the text cache, e.g. {missing[0]!r}")
        emb = torch.stack([self.entries[t][0] for t in texts])
        mask = torch.stack([self.entries[t][1] for t in texts])
        return emb, mask

    def save(self, path: str | Path) -> None:
        from safetensors.torch import save_file

        from gevrm_cli.utils import atomic_path

        texts = list(self.entries)
        tensors = {}
        for i, t in enumerate(texts):
            emb, mask = self.entries[t]
            tensors[f"emb/{i}"] = emb[mask].contiguous()  # real tokens only (class docstring)
            tensors[f"mask/{i}"] = mask.to(torch.uint8)
        meta = {"format": self.FORMAT, "texts": json.dumps(texts), "layout": "tokens"}
        with atomic_path(path, suffix=".safetensors") as tmp:
            save_file(tensors, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | Path) -> TextEmbeddingCache:
        from safetensors import safe_open

        path = Path(path)
        if not path.is_file():
            raise DatasetFormatError(path, "text-embedding cache not found")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if meta.get("format") != cls.FORMAT:
                    raise DatasetFormatError(path, f"not a {cls.FORMAT} file (format={meta.get('format')!r})")
                texts = json.loads(meta["texts"])
                entries = {}
                for i, t in enumerate(texts):
                    emb, mask = f.get_tensor(f"emb/{i}"), f.get_tensor(f"mask/{i}").bool()
                    if meta.get("layout") == "tokens":  # scatter the real tokens back into (L, D)
                        full = emb.new_zeros(mask.shape[0], emb.shape[1])
                        full[mask] = emb
                        emb = full
                    entries[t] = (emb, mask)
        except DatasetFormatError:
            raise
        except Exception as e:  # SafetensorError (not an OSError), JSON/KeyError on foreign metadata
            raise DatasetFormatError(path, f"unreadable text-embedding cache ({e})") from e
        return cls(entries)


class CachedTextEncoder:
    """Serves a :class:`TextEmbeddingCache`; unknown texts go to ``fallback`` (and are cached) or raise."""

    def __init__(self, cache: TextEmbeddingCache, fallback: TextEncoder | None = None) -> None:
        if not len(cache) and fallback is None:
            raise ValueError("CachedTextEncoder needs a non-empty cache or a fallback encoder")
        self.cache, self.fallback = cache, fallback
        if len(cache):
            e, _ = next(iter(cache.entries.values()))
            self.model_max_length, self.output_dim = int(e.shape[0]), int(e.shape[1])
        else:
            self.model_max_length, self.output_dim = fallback.model_max_length, fallback.output_dim

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.fallback is not None:
            self.cache.add(self.fallback, texts)
        return self.cache.lookup(list(texts))

    def null(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encode([""] * n)
