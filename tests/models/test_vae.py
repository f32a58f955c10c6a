"""Video VAE: shapes, Open-Sora frame arithmetic, causality, legal-count errors, release sizes."""

from __future__ import annotations

import pytest
import torch

from gevrm_cli.errors import ConfigError
from gevrm_cli.models.vae2d import SpatialVAE, VAE2DConfig
from gevrm_cli.models.vae3d import (
    TemporalVAEConfig,
    VideoAutoencoder,
    VideoVAEConfig,
    check_frame_count,
    is_legal_frame_count,
    latent_frames,
    nearest_legal_frame_count,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def vae() -> VideoAutoencoder:
    torch.manual_seed(0)
    return VideoAutoencoder(VideoVAEConfig.tiny()).eval()


@pytest.mark.parametrize(
    ("frames", "latent"),
    [
        (1, 1),
        (8, 2),
        (16, 4),
        (17, 5),
        (20, 6),
        (34, 10),
        (51, 15),
        (68, 20),
        (102, 30),
        (204, 60),
        (408, 120),
    ],
)
def test_latent_frames_match_opensora_table(frames: int, latent: int) -> None:
    assert latent_frames(frames) == latent


@pytest.mark.parametrize("frames", [1, 5, 17, 20, 51])
def test_encode_decode_shapes(vae: VideoAutoencoder, frames: int) -> None:
    x = torch.rand(1, 3, frames, 32, 24) * 2 - 1
    with torch.no_grad():
        z = vae.encode(x, generator=torch.Generator().manual_seed(0))
        y = vae.decode(z, frames)
    assert z.shape == (1, 4, latent_frames(frames), 4, 3)
    assert vae.latent_shape(frames, 32, 24) == tuple(z.shape[1:])
    assert y.shape == x.shape


def test_spatial_vae_downsamples_8x_and_scales() -> None:
    torch.manual_seed(0)
    vae = SpatialVAE(VAE2DConfig.tiny(micro_batch_size=2))
    x = torch.rand(5, 3, 40, 16) * 2 - 1
    with torch.no_grad():
        z = vae.encode(x, sample=False)
        raw = vae.module.encode(x).mean
        assert z.shape == (5, 4, 5, 2)
        torch.testing.assert_close(z, raw * 0.18215)
        assert vae.decode(z).shape == x.shape


def test_encode_is_stochastic_but_seeded(vae: VideoAutoencoder) -> None:
    x = torch.rand(1, 3, 5, 16, 16) * 2 - 1
    with torch.no_grad():
        a = vae.encode(x, generator=torch.Generator().manual_seed(3))
        b = vae.encode(x, generator=torch.Generator().manual_seed(3))
        c = vae.encode(x, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_temporal_vae_is_causal(vae: VideoAutoencoder) -> None:
    # latent j of a chunk covers pixel frames up to 4j (frame 0 has its own latent).
    x = torch.rand(1, 3, 13, 16, 16) * 2 - 1
    x2 = x.clone()
    x2[:, :, 9:] = torch.rand(1, 3, 4, 16, 16)  # change frames 9..12 -> only latent 3 may change
    with torch.no_grad():
        z, z2 = vae.encode(x, sample=False), vae.encode(x2, sample=False)
    torch.testing.assert_close(z[:, :, :3], z2[:, :, :3], rtol=0, atol=0)
    assert not torch.allclose(z[:, :, 3], z2[:, :, 3])


def test_legal_prefix_encodes_like_full_clip(vae: VideoAutoencoder) -> None:
    x = torch.rand(1, 3, 17, 16, 16) * 2 - 1
    with torch.no_grad():
        full = vae.encode(x, sample=False)
        prefix = vae.encode(x[:, :, :5], sample=False)
    torch.testing.assert_close(prefix, full[:, :, :2], rtol=0, atol=1e-6)


def test_upstream_norm_is_not_causal() -> None:
    """The documented deviation: chunk-wide GroupNorm statistics leak later frames into earlier latents."""
    torch.manual_seed(0)
    temporal = TemporalVAEConfig(filters=8, num_res_blocks=1, num_groups=4, causal_norm=False)
    vae = VideoAutoencoder(VideoVAEConfig.tiny(temporal=temporal))
    x = torch.rand(1, 3, 9, 16, 16) * 2 - 1
    x2 = x.clone()
    x2[:, :, 5:] += 1.0
    with torch.no_grad():
        assert not torch.allclose(vae.encode(x, sample=False)[:, :, 0], vae.encode(x2, sample=False)[:, :, 0])


def test_chunks_are_independent(vae: VideoAutoencoder) -> None:
    x = torch.rand(1, 3, 34, 16, 16) * 2 - 1
    with torch.no_grad():
        z = vae.encode(x, sample=False)
        second = vae.encode(x[:, :, 17:], sample=False)
    torch.testing.assert_close(z[:, :, 5:], second, rtol=0, atol=1e-6)


def test_legal_counts_and_nearest() -> None:
    assert [n for n in range(1, 40) if is_legal_frame_count(n)] == [
        1,
        5,
        9,
        13,
        17,
        18,
        22,
        26,
        30,
        34,
        35,
        39,
    ]
    assert nearest_legal_frame_count(16) == 17
    assert nearest_legal_frame_count(50) == 51
    assert nearest_legal_frame_count(0) == 1
    assert check_frame_count(51) == 15
    with pytest.raises(ConfigError, match="nearest legal count is 17") as e:
        check_frame_count(16)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError):
        latent_frames(0)


def test_decode_rejects_wrong_num_frames(vae: VideoAutoencoder) -> None:
    z = torch.zeros(1, 4, 5, 2, 2)
    with pytest.raises(ValueError, match="needs 4 latent frames"):
        vae.decode(z, 16)


def test_release_sizes_match_opensora() -> None:
    """OpenSoraVAE_V1_2 ≈ 83.7 M (2D) + 309.7 M (temporal) parameters (opensora.md §2.1)."""
    with torch.device("meta"):
        vae = VideoAutoencoder(VideoVAEConfig.opensora_v1_2())
    n2d = sum(p.numel() for p in vae.spatial_vae.parameters())
    n3d = sum(p.numel() for p in vae.temporal_vae.parameters())
    assert abs(n2d / 1e6 - 83.7) < 0.1
    assert abs(n3d / 1e6 - 309.7) < 0.1
    sd = vae.state_dict()
    assert sd["shift"].shape == (1, 4, 1, 1, 1)
    assert sd["temporal_vae.encoder.conv_blocks.1.conv.weight"].shape == (256, 256, 3, 3, 3)
    assert sd["temporal_vae.decoder.conv_blocks.2.conv.weight"].shape == (1024, 512, 3, 3, 3)
    assert sd["spatial_vae.module.encoder.mid_block.attentions.0.to_q.weight"].shape == (512, 512)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="norm_num_groups"):
        VAE2DConfig(block_out_channels=(10, 20), norm_num_groups=4)
    with pytest.raises(ValueError, match="micro_frame_size"):
        VideoVAEConfig.tiny(micro_frame_size=16)
