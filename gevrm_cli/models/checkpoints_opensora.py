"""Load the released Open-Sora v1.2 weights (``STDiT3``, ``OpenSoraVAE_V1_2``) into our modules.

Our modules keep the published state-dict names (docs/opensora.md §1.9, §2.3), so mapping is small:
strip wrapper prefixes (``module.``, ``_orig_mod.``), drop the non-persistent ``pos_embed``, rename
PixArt's ``blocks.`` to ``spatial_blocks.``, and translate pre-0.14 diffusers attention names
(``query``/``key``/``value``/``proj_attn``) in the spatial VAE. Loading is checked the way nanoGPT's
``from_pretrained`` does: every key present on both sides with equal shapes, otherwise a
:class:`CheckpointMismatchError` lists the missing, unexpected and mis-shaped keys. ``allow_partial``
names key prefixes that may stay freshly initialised (e.g. ``("y_embedder.",)`` when the caption width
differs from T5's 4096): keys under them are skipped instead of raising.

    sd = read_state_dict("weights/OpenSora-STDiT-v3", "OpenSora-STDiT-v3", STDIT3_URL)
    report = load_checked(model, map_opensora_stdit3_keys(sd), source="OpenSora-STDiT-v3")
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from gevrm_cli.errors import DatasetFormatError, MissingWeightsError
from gevrm_cli.models.stdit import STDiTConfig

log = logging.getLogger(__name__)

STDIT3_URL = "https://huggingface.co/hpcai-tech/OpenSora-STDiT-v3"
VAE_URL = "https://huggingface.co/hpcai-tech/OpenSora-VAE-v1.2"
_LIST_LIMIT = 12  # keys named per category in an error line


class CheckpointMismatchError(DatasetFormatError):
    """A checkpoint's keys or shapes do not match the model."""


@dataclass
class LoadReport:
    """What a checked load did."""

    loaded: int
    """Tensors copied into the model."""
    fresh: list[str] = field(default_factory=list)
    """Model keys left at their initialisation (allowed by ``allow_partial``)."""
    ignored: list[str] = field(default_factory=list)
    """Checkpoint keys not used (allowed by ``allow_partial``)."""


def read_state_dict(path: str | Path, name: str, url: str | None = None) -> dict[str, torch.Tensor]:
    """Read ``path`` (a ``.safetensors`` file or a folder holding ``model.safetensors``) on the CPU."""
    from safetensors.torch import load_file

    path = Path(path)
    file = path / "model.safetensors" if path.is_dir() else path
    if not file.is_file():
        raise MissingWeightsError(name, searched=[str(file)], url=url)
    try:
        return load_file(str(file), device="cpu")
    except Exception as e:  # safetensors raises SafetensorError/OSError on corrupt files
        raise DatasetFormatError(file, f"not a readable safetensors file ({e})") from e


def stdit_config_from_opensora(config: Mapping[str, object] | str | Path, **overrides: object) -> STDiTConfig:
    """Our STDiTConfig from the hub's ``config.json`` (dict or path); unknown upstream keys are ignored."""
    if not isinstance(config, Mapping):
        config = json.loads(Path(config).read_text())
    keep = (
        "in_channels", "patch_size", "hidden_size", "depth", "num_heads", "mlp_ratio", "class_dropout_prob",
        "pred_sigma", "caption_channels", "model_max_length", "qk_norm", "input_sq_size", "freeze_y_embedder",
        "only_train_temporal",
    )  # fmt: skip
    kw = {k: config[k] for k in keep if k in config}
    kw.update(overrides)
    return STDiTConfig(**kw)


def _strip_prefixes(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in sd.items():
        for p in ("module.", "_orig_mod."):
            while k.startswith(p):
                k = k[len(p) :]
        out[k] = v
    return out


def map_opensora_stdit3_keys(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Released/PixArt STDiT3 names -> ours (identity for the v1.2 hub file)."""
    out = {}
    for k, v in _strip_prefixes(sd).items():
        if k == "pos_embed" or k.startswith("pos_embed."):
            continue  # fixed sin-cos, recomputed (upstream deletes it as well)
        if k.startswith("blocks."):  # PixArt-Σ init checkpoints
            k = "spatial_" + k
        out[k] = v
    return out


_OLD_ATTN = {".query.": ".to_q.", ".key.": ".to_k.", ".value.": ".to_v.", ".proj_attn.": ".to_out.0."}


def map_opensora_vae_keys(sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Released OpenSoraVAE_V1_2 names -> ours (identity for the hub file; old diffusers names translated)."""
    out = {}
    for k, v in _strip_prefixes(sd).items():
        for old, new in _OLD_ATTN.items():
            if ".attentions." in k and old in k:
                k = k.replace(old, new)
                if v.ndim == 4 and v.shape[-2:] == (1, 1):  # 1x1-conv attention weights -> Linear
                    v = v[:, :, 0, 0]
        out[k] = v
    return out


def _fmt(keys: Sequence[str]) -> str:
    shown = ", ".join(keys[:_LIST_LIMIT])
    return shown + (f" … (+{len(keys) - _LIST_LIMIT} more)" if len(keys) > _LIST_LIMIT else "")


def load_checked(
    model: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    allow_partial: Sequence[str] = (),
    source: str = "state dict",
) -> LoadReport:
    """Copy ``state_dict`` into ``model`` after checking keys and shapes; raise listing every problem.

    Keys under an ``allow_partial`` prefix may be missing, unexpected or mis-shaped: those model
    entries keep their initialisation (reported in ``LoadReport.fresh``).
    """
    allow = tuple(allow_partial)
    own = model.state_dict()

    def allowed(k: str) -> bool:
        return k.startswith(allow) if allow else False

    missing = [k for k in own if k not in state_dict]
    unexpected = [k for k in state_dict if k not in own]
    mis = [k for k in own if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)]
    problems = []
    if bad := [k for k in missing if not allowed(k)]:
        problems.append(f"{len(bad)} missing key(s): {_fmt(bad)}")
    if bad := [k for k in unexpected if not allowed(k)]:
        problems.append(f"{len(bad)} unexpected key(s): {_fmt(bad)}")
    if bad := [k for k in mis if not allowed(k)]:
        shapes = [f"{k} (checkpoint {list(state_dict[k].shape)} vs model {list(own[k].shape)})" for k in bad]
        problems.append(f"{len(bad)} shape mismatch(es): {_fmt(shapes)}")
    if problems:
        hint = "; pass allow_partial=(prefix, …) for parts that may stay fresh" if not allow else ""
        raise CheckpointMismatchError(source, "; ".join(problems) + hint)

    use = {k: v for k, v in state_dict.items() if k in own and k not in mis}
    model.load_state_dict(use, strict=False)
    report = LoadReport(loaded=len(use), fresh=sorted(set(missing) | set(mis)), ignored=sorted(unexpected))
    if report.fresh or report.ignored:
        log.info(
            "%s: %d loaded, %d left fresh, %d ignored",
            source,
            report.loaded,
            len(report.fresh),
            len(report.ignored),
        )
    return report


def load_opensora_stdit3(
    model: nn.Module, path: str | Path | Mapping[str, torch.Tensor], allow_partial: Sequence[str] = ()
) -> LoadReport:
    """Load ``hpcai-tech/OpenSora-STDiT-v3`` weights (file, folder or state dict) into an STDiT3."""
    sd = path if isinstance(path, Mapping) else read_state_dict(path, "OpenSora-STDiT-v3", STDIT3_URL)
    source = "OpenSora-STDiT-v3" if isinstance(path, Mapping) else str(path)
    return load_checked(model, map_opensora_stdit3_keys(sd), allow_partial, source)


def load_opensora_vae(
    model: nn.Module, path: str | Path | Mapping[str, torch.Tensor], allow_partial: Sequence[str] = ()
) -> LoadReport:
    """Load ``hpcai-tech/OpenSora-VAE-v1.2`` weights into a VideoAutoencoder."""
    sd = path if isinstance(path, Mapping) else read_state_dict(path, "OpenSora-VAE-v1.2", VAE_URL)
    source = "OpenSora-VAE-v1.2" if isinstance(path, Mapping) else str(path)
    return load_checked(model, map_opensora_vae_keys(sd), allow_partial, source)
