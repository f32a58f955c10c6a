"""A tiny released-style Open-Sora VAE folder (hpcai-tech/OpenSora-VAE-v1.2's layout), made in code.

The real folder is ~1.5 GB; this one holds a ``model.safetensors`` under the published state-dict
names (``spatial_vae.module.encoder.conv_in.weight``, ``temporal_vae.encoder.conv_in.conv.weight``, …;
our VideoAutoencoder keeps them, tests/models/test_opensora_keys.py checks that against the
published shapes) at a small width, and a hub-style ``config.json`` (no gevrm ``kind``), so
`gevrm encode --vae FOLDER` meets the layout it will meet.

    folder = write_fake_opensora_vae(tmp_path / "OpenSora-VAE-v1.2", VideoVAEConfig.tiny())
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gevrm_cli.models.vae3d import VideoAutoencoder, VideoVAEConfig


def write_fake_opensora_vae(folder: str | Path, cfg: VideoVAEConfig | None = None, seed: int = 0) -> Path:
    """Write ``folder/model.safetensors`` (random weights of ``cfg``, default tiny) and ``config.json``."""
    from safetensors.torch import save_file

    cfg = cfg or VideoVAEConfig.tiny()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        state = VideoAutoencoder(cfg).state_dict()
    save_file({k: v.contiguous() for k, v in state.items()}, str(folder / "model.safetensors"))
    config = {  # the fields of the hub's config.json that name the pipeline
        "architectures": ["VideoAutoencoderPipeline"],
        "model_type": "VideoAutoencoderPipeline",
        "micro_frame_size": cfg.micro_frame_size,
        "shift": list(cfg.shift),
        "scale": list(cfg.scale),
        "vae_2d": {"type": "VideoAutoencoderKL"},
        "vae_temporal": {"type": "VAE_Temporal_SD"},
    }
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    return folder
