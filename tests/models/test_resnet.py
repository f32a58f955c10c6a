"""ResNet-34 bridge encoder: shapes, config checks, and loading torchvision-named ImageNet weights."""

from __future__ import annotations

import pytest
import torch

from gevrm_cli.errors import MissingWeightsError
from gevrm_cli.models.resnet import (
    ResNetConfig,
    ResNetEncoder,
    load_torchvision_file,
    load_torchvision_weights,
    spatial_softmax,
)


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: intra-op threads only oversubscribe them for these tiny models.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def torchvision_resnet34_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """torchvision's published resnet34 key names and shapes, with random values (no torchvision here)."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int) -> None:
        sd[f"{prefix}.weight"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.bias"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_mean"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_var"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(100)

    sd["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=g) * 0.05
    bn("bn1", 64)
    c_in = 64
    for i, (depth, c) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512))):
        for j in range(depth):
            p = f"layer{i + 1}.{j}"
            sd[f"{p}.conv1.weight"] = torch.randn(c, c_in if j == 0 else c, 3, 3, generator=g) * 0.05
            bn(f"{p}.bn1", c)
            sd[f"{p}.conv2.weight"] = torch.randn(c, c, 3, 3, generator=g) * 0.05
            bn(f"{p}.bn2", c)
            if j == 0 and i > 0:
                sd[f"{p}.downsample.0.weight"] = torch.randn(c, c_in, 1, 1, generator=g) * 0.05
                bn(f"{p}.downsample.1", c)
        c_in = c
    sd["fc.weight"] = torch.randn(1000, 512, generator=g) * 0.01
    sd["fc.bias"] = torch.zeros(1000)
    return sd


def test_resnet34_shapes_and_parameter_count():
    enc = ResNetEncoder(ResNetConfig())
    out = enc(torch.rand(2, 3, 64, 64))
    assert out.shape == (2, 512)
    # torchvision resnet34 has 21.80M parameters, 0.51M of them in fc; 2 extra input channels add 6272.
    n = sum(p.numel() for p in enc.parameters())
    assert n == 21_797_672 - 513_000 + 2 * 64 * 49


def test_small_recipe_widths_and_depths():
    enc = ResNetEncoder(ResNetConfig(depths=(1, 1), base_width=8))
    assert enc.out_dim == 16
    assert enc(torch.rand(3, 3, 32, 32)).shape == (3, 16)
    with pytest.raises(ValueError, match="base_width"):
        ResNetConfig(base_width=6, groups=4)
    with pytest.raises(ValueError, match="images"):
        enc(torch.rand(3, 32, 32, 3))


def test_spatial_softmax_head_says_where_features_fire():
    enc = ResNetEncoder(ResNetConfig(depths=(1, 1), base_width=8, pooling="spatial_softmax"))
    assert enc.out_dim == 32 and enc(torch.rand(2, 3, 32, 32)).shape == (2, 32)
    x = torch.zeros(2, 1, 8, 8)
    x[0, 0, 1, 6] = x[1, 0, 6, 1] = 50.0  # one sharp peak: top right, bottom left
    kp = spatial_softmax(x)  # (B, 2C) = [x..., y...]
    ref = torch.linspace(-1, 1, 8)
    torch.testing.assert_close(kp, torch.stack([ref[[6, 1]], ref[[1, 6]]], dim=1), atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="pooling"):
        ResNetConfig(pooling="max")


def test_groupnorm_makes_output_independent_of_batch():
    enc = ResNetEncoder(ResNetConfig(depths=(1, 1), base_width=8)).train()
    x = torch.rand(4, 3, 32, 32)
    torch.testing.assert_close(enc(x)[:1], enc(x[:1]), rtol=1e-5, atol=1e-5)


def test_load_torchvision_names_reports_groupnorm_differences():
    sd = torchvision_resnet34_state_dict()
    assert len(sd) == 218  # torchvision resnet34().state_dict() has 218 entries
    enc = ResNetEncoder(ResNetConfig(add_spatial_coordinates=False, act="relu", input_norm="imagenet"))
    report = load_torchvision_weights(enc, sd)
    # 36 norm layers x (running_mean, running_var, num_batches_tracked) have no GroupNorm counterpart.
    assert len(report.skipped_groupnorm) == 108
    assert all(
        k.endswith(("running_mean", "running_var", "num_batches_tracked")) for k in report.skipped_groupnorm
    )
    assert report.skipped_other == ["fc.weight", "fc.bias"]
    assert len(report.loaded) == 108 and not report.missing and not report.shape_mismatch
    mine = enc.state_dict()
    for k in ("conv1.weight", "layer3.0.downsample.0.weight", "layer4.2.bn2.weight"):
        torch.testing.assert_close(mine[k], sd[k])


def test_load_adapts_conv1_for_coordinate_channels(tmp_path):
    sd = torchvision_resnet34_state_dict()
    enc = ResNetEncoder(ResNetConfig())  # bridge variant: 5 input channels
    torch.save(sd, tmp_path / "resnet34.pth")
    report = load_torchvision_file(enc, tmp_path / "resnet34.pth")
    assert report.adapted == ["conv1.weight"]
    w = enc.state_dict()["conv1.weight"]
    torch.testing.assert_close(w[:, :3], sd["conv1.weight"])
    assert float(w[:, 3:].abs().max()) == 0.0
    with pytest.raises(MissingWeightsError, match="resnet34"):
        load_torchvision_file(enc, tmp_path / "absent.pth")


def test_deeper_source_keys_are_reported_for_a_truncated_encoder():
    enc = ResNetEncoder(ResNetConfig(depths=(1, 1)))
    report = load_torchvision_weights(enc, torchvision_resnet34_state_dict())
    assert "layer3.0.conv1.weight" in report.skipped_other
    assert "layer1.0.conv1.weight" in report.loaded
    assert not report.missing
