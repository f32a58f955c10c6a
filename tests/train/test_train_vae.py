"""`gevrm train vae`: the tiny VAE learns to reconstruct the tiny dataset; checkpoints reload."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from gevrm_cli.config import load_config
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.train.clips import ClipsConfig, VideoClips
from gevrm_cli.train.vae import VAETrainConfig, load_vae, train_vae


def _cfg(data: Path, out: Path, **train) -> VAETrainConfig:
    t = {"steps": 20, "batch_size": 2, "lr": 3e-3, "device": "cpu", "out": str(out), "log_every": 5, **train}
    sets = [f"train.{k}={v}" for k, v in t.items()]
    sets += ["clips.frames=5", "clips.size=32", "clips.source=episodes", "clips.stride=3"]
    return load_config(VAETrainConfig, "recipes/minicalvin/vae.yaml", sets, data=str(data))


def test_vae_learns_and_reloads(tiny_h5: Path, tmp_path: Path) -> None:
    res = train_vae(_cfg(tiny_h5, tmp_path))
    first = res.history[0]["l1"]
    last = res.history[-1]["l1"]
    assert last < 0.6 * first, (first, last)
    vae = load_vae(str(tmp_path))
    clip = VideoClips(tiny_h5, ClipsConfig(frames=5, size=32, source="episodes"))[0]["video"][None]
    with torch.no_grad():
        z = vae.encode(clip, sample=False)
        rec = vae.decode(z, 5)
    assert z.shape == (1, 4, 2, 4, 4) and rec.shape == clip.shape


def test_clip_selection_errors(tiny_h5: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="nearest legal count is 5"):
        load_config(VAETrainConfig, None, ["clips.frames=6"], data=str(tiny_h5))
    with pytest.raises(ConfigError, match="cameras: rgb_static"):
        VideoClips(tiny_h5, ClipsConfig(camera="rgb_gripper"))
    cfg = load_config(
        VAETrainConfig,
        None,
        ["clips.frames=34", f"train.out={tmp_path}", "train.device=cpu"],
        data=str(tiny_h5),
    )
    with pytest.raises(GevrmError, match=r"no samples.*clips of 34 rows that fit: 0"):
        train_vae(cfg)
