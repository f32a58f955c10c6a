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


def test_logvar_init_sets_the_posterior_noise() -> None:
    from gevrm_cli.models.vae3d import VideoVAEConfig
    from gevrm_cli.train.vae import TrainableVAE, init_logvar

    torch.manual_seed(0)
    vae = TrainableVAE(VideoVAEConfig.tiny())
    x = torch.rand(1, 3, 5, 32, 32) * 2 - 1
    frames = x.permute(0, 2, 1, 3, 4).reshape(5, 3, 32, 32)
    assert vae.spatial_vae.module.encode(frames).std.mean() > 0.5  # diffusers init: std ~ 1
    mean_before = vae.spatial_vae.module.encode(frames).mean
    init_logvar(vae, -6.0)
    post_s = vae.spatial_vae.module.encode(frames)
    torch.testing.assert_close(post_s.std, torch.full_like(post_s.std, float(torch.exp(torch.tensor(-3.0)))))
    torch.testing.assert_close(post_s.mean, mean_before)  # only the variance half changed
    post_t = vae.temporal_vae.encode(post_s.mean[None].permute(0, 2, 1, 3, 4))
    torch.testing.assert_close(post_t.logvar, torch.full_like(post_t.logvar, -6.0))


def test_recipe_adds_the_per_frame_loss(tiny_h5: Path) -> None:
    from gevrm_cli.train.vae import build_vae, make_loss

    cfg = _cfg(tiny_h5, Path("unused"))
    assert cfg.loss.spatial_weight > 0 and cfg.model.spatial.scaling_factor == 1.0
    vae, _ = build_vae(cfg)
    assert float(vae.temporal_vae.quant_conv.conv.bias[4:].detach().mean()) == cfg.logvar_init
    video = VideoClips(tiny_h5, cfg.clips)[0]["video"][None]
    loss, info = make_loss(cfg.loss)(vae, {"video": video})
    expected = info["l1"] + cfg.loss.spatial_weight * info["l1_spatial"]
    expected += cfg.loss.kl_weight * info["kl"] + cfg.loss.latent_weight * info["latent_mse"]
    assert abs(float(loss) - expected) < 1e-5


class _Copy(torch.nn.Module):
    """A 'VAE' whose reconstruction is a fixed tensor: the loss alone is under test."""

    def __init__(self, rec: torch.Tensor) -> None:
        super().__init__()
        self.rec = rec

    def forward(self, x: torch.Tensor, sample: bool = True, spatial: bool = False) -> dict:
        return {"recon": self.rec, "recon_spatial": self.rec, "kl": torch.tensor(0.0)}


def test_foreground_weight_counts_pixels_away_from_the_median_frame_more(tiny_h5: Path) -> None:
    from gevrm_cli.train.vae import VAELossConfig, make_loss, median_frame

    x = -torch.ones(1, 3, 2, 8, 8)
    x[..., :2, :2] = 1.0  # a 2x2 "block" on a background equal to the median frame
    rec = -torch.ones_like(x)  # the block left out: error 2 on 4 of 64 pixels
    median = -torch.ones(3, 8, 8)
    plain = make_loss(VAELossConfig(), median=median)(_Copy(rec), {"video": x})[0]
    weighted = make_loss(VAELossConfig(foreground_weight=10.0), median=median)(_Copy(rec), {"video": x})[0]
    assert float(plain) == pytest.approx(2 * 4 / 64)
    assert float(weighted) == pytest.approx(2 * 11 * 4 / (60 + 11 * 4))  # weighted mean of |error|

    clips = VideoClips(tiny_h5, ClipsConfig(frames=3, size=16, stride=5, frame_interval=1, source="episodes"))
    m = median_frame(clips, samples=8)
    assert m.shape == (3, 16, 16) and float(m.min()) >= -1 and float(m.max()) <= 1


def _two_scene_h5(path: Path, size: int = 16, length: int = 12) -> Path:
    """Scene A on a dark desk, scene B on a bright one, two episodes each; a 2x2 white block wanders."""
    import numpy as np

    from gevrm_cli.data.ingest.calvin import ACTION_SPACE
    from gevrm_cli.data.writer import DatasetWriter

    rng = np.random.default_rng(0)
    w = DatasetWriter(path, source_format="calvin", fps=30, codec="none", action_space=ACTION_SPACE)
    for e, (scene, desk) in enumerate([("A", 40), ("B", 200), ("A", 40), ("B", 200)]):
        frames = np.full((length, size, size, 3), desk, np.uint8)
        for t in range(length):
            y, x = rng.integers(0, size - 2, 2)
            frames[t, y : y + 2, x : x + 2] = 255
        w.add_episode({"rel_actions": np.zeros((length, 7), np.float32)}, {"rgb_static": frames},
                      source=f"ep{e}", scene=scene)  # fmt: skip
    return w.finalize()


def test_the_foreground_weight_measures_each_scene_against_its_own_desk(tmp_path: Path) -> None:
    """With several scenes each clip's background is its scene's median frame, so only the block
    counts as foreground; one median over both desks would flag the whole of one scene's frame."""
    from gevrm_cli.train.vae import VAELossConfig, make_loss, median_frame, scene_medians

    data = _two_scene_h5(tmp_path / "ab.h5")
    clips = VideoClips(data, ClipsConfig(frames=3, size=16, stride=2, frame_interval=1, source="episodes"))
    med = scene_medians(clips, samples=16)
    assert med.frames.shape == (2, 3, 16, 16) and med.episode_row.tolist() == [0, 1, 0, 1]
    dark, bright = 40 / 127.5 - 1, 200 / 127.5 - 1
    assert torch.allclose(med.frames[0], torch.full((3, 16, 16), dark), atol=0.02)
    assert torch.allclose(med.frames[1], torch.full((3, 16, 16), bright), atol=0.02)

    batch = {"video": torch.stack([clips[0]["video"], clips[len(clips) - 1]["video"]]),
             "episode": torch.tensor([clips[0]["episode"], clips[len(clips) - 1]["episode"]])}  # fmt: skip
    assert batch["episode"].tolist() == [0, 3]  # one clip of each scene
    block = (batch["video"] > 0.99).all(1, keepdim=True)  # (B, 1, T, H, W): the 2x2 blocks
    # a reconstruction that is off by 1 on the blocks only: the weighted mean says how much they count
    rec = torch.where(block.expand_as(batch["video"]), batch["video"] - 1.0, batch["video"])
    n_block, n = float(block.sum()), block.numel()
    per_scene = float(make_loss(VAELossConfig(foreground_weight=10.0), median=med)(_Copy(rec), batch)[0])
    assert per_scene == pytest.approx(11 * n_block / (n - n_block + 11 * n_block), rel=1e-5)
    one = median_frame(clips, samples=16)  # one median: one scene's whole desk is "foreground" too
    pooled = float(make_loss(VAELossConfig(foreground_weight=10.0), median=one)(_Copy(rec), batch)[0])
    assert pooled < 0.5 * per_scene


def test_one_scene_gets_the_single_median_frame(tiny_h5: Path) -> None:
    from gevrm_cli.train.vae import median_frame, scene_medians

    clips = VideoClips(tiny_h5, ClipsConfig(frames=3, size=16, stride=5, frame_interval=1, source="episodes"))
    med = scene_medians(clips, samples=8)
    assert med.frames.shape == (1, 3, 16, 16) and set(med.episode_row.tolist()) == {0}
    assert torch.equal(med.frames[0], median_frame(clips, samples=8))
