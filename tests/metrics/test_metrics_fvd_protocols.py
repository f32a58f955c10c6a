"""FVD protocols: each publisher's constants, frame preprocessing and covariance, pinned by hand.

stylegan-v (i3d_torchscript.pt): squash to 224², x/255·2 − 1, biased covariance, BatchNorm eps 1e-3.
videogpt (i3d_pretrained_400.pt): shorter side to 224 + centre crop, (x/255 − 0.5)·2, unbiased
covariance, BatchNorm eps 1e-5. The expected values below come from the bilinear formula
(align_corners=False: source = (dst + 0.5) · in/out − 0.5, clamped at the edges) applied to a
linear ramp, where bilinear interpolation is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from metrics_helpers import write_generated

from gevrm_cli.errors import ConfigError, MissingWeightsError
from gevrm_cli.metrics.fvd import (
    FVD_PROTOCOLS,
    I3D,
    I3DConfig,
    Unit3D,
    center_crop_size,
    preprocess_center_crop,
    preprocess_squash,
    protocol_for_file,
)
from gevrm_cli.metrics.run import MetricsConfig, Networks, compute_metrics, load_networks


def _ramp(h: int, w: int) -> torch.Tensor:
    """One 1-frame video whose pixel value is its column index: uint8 (1, 1, H, W, 3)."""
    cols = torch.arange(w, dtype=torch.uint8).view(1, 1, 1, w, 1)
    return cols.expand(1, 1, h, w, 3).contiguous()


def test_protocol_constants_and_default_per_file():
    sg, vg = FVD_PROTOCOLS["stylegan-v"], FVD_PROTOCOLS["videogpt"]
    assert (sg.bn_eps, sg.frames, sg.unbiased) == (1e-3, "squash", False)
    assert (vg.bn_eps, vg.frames, vg.unbiased) == (1e-5, "center-crop", True)
    assert protocol_for_file("i3d_torchscript.pt") is sg and protocol_for_file("i3d_pretrained_400.pt") is vg
    for eps in (1e-3, 1e-5):
        m = I3D(I3DConfig(width=0.0625, bn_eps=eps))
        bns = [mod for mod in m.modules() if isinstance(mod, torch.nn.BatchNorm3d)]
        assert len(bns) == 57 and {bn.eps for bn in bns} == {eps}  # every Unit3D but the logits


def test_unit3d_applies_the_protocol_eps():
    # 1×1×1 conv of weight 1 then BatchNorm: (x − mean) / sqrt(var + eps) · γ + β, then ReLU.
    x = torch.tensor([0.5, 2.0, 3.0]).view(1, 1, 3, 1, 1)
    for eps in (1e-3, 1e-5):
        u = Unit3D(1, 1, eps=eps).eval()
        with torch.no_grad():
            u.conv3d.weight.fill_(1.0)
            u.bn.running_mean.fill_(1.0)
            u.bn.running_var.fill_(1e-3)  # small variance: eps 1e-3 vs 1e-5 changes the output ~1.4×
            u.bn.weight.fill_(2.0)
            u.bn.bias.fill_(0.5)
            got = u(x).flatten().tolist()
        want = [max(0.0, (v - 1.0) / math.sqrt(1e-3 + eps) * 2.0 + 0.5) for v in (0.5, 2.0, 3.0)]
        assert got == pytest.approx(want, rel=1e-5)


def test_squash_is_bilinear_to_224_then_x_over_255_times_2_minus_1():
    out = preprocess_squash(_ramp(64, 80))
    assert out.shape == (1, 3, 1, 224, 224)
    src = np.clip((np.arange(224) + 0.5) * 80 / 224 - 0.5, 0, 79)  # clamped at both edges
    want = src / 255 * 2 - 1
    np.testing.assert_allclose(out[0, 0, 0, 100].numpy(), want, atol=2e-6)
    np.testing.assert_allclose(out[0, 2, 0, 0].numpy(), want, atol=2e-6)  # every row, every channel


@pytest.mark.parametrize(
    ("h", "w", "size", "offset"),
    [
        (64, 80, (224, 280), 28),  # scale 3.5: width 280, crop 28 columns each side
        (50, 70, (224, 314), 45),  # scale 4.48: ceil(313.6) = 314, crop (314 − 224) // 2 = 45 on the left
    ],
)
def test_center_crop_is_shorter_side_224_then_centre(h, w, size, offset):
    assert center_crop_size(h, w) == size and center_crop_size(w, h) == size[::-1]
    out = preprocess_center_crop(_ramp(h, w))
    assert out.shape == (1, 3, 1, 224, 224)
    src = (np.arange(224) + offset + 0.5) * w / size[1] - 0.5  # all interior: no clamping
    want = (src / 255 - 0.5) * 2
    np.testing.assert_allclose(out[0, 0, 0, 7].numpy(), want, atol=2e-6)
    # Tall frames crop rows the same way.
    tall = preprocess_center_crop(_ramp(h, w).transpose(2, 3).contiguous())
    np.testing.assert_allclose(tall[0, 1, 0, :, 3].numpy(), want, atol=2e-6)


def test_square_224_frames_pass_through_both_protocols():
    v = torch.randint(0, 256, (2, 3, 224, 224, 3), dtype=torch.uint8)
    want = v.permute(0, 4, 1, 2, 3).float() / 255 * 2 - 1
    torch.testing.assert_close(preprocess_squash(v), want, rtol=0, atol=1e-6)
    torch.testing.assert_close(preprocess_center_crop(v), want, rtol=0, atol=1e-6)


class _ValueDetector:
    """Feature 0 = the clip's mean pixel value, the other 399 are 0 (so FD is the 1-D formula)."""

    implementation = "test: mean pixel value"

    def __call__(self, videos: torch.Tensor) -> torch.Tensor:
        f = torch.zeros(videos.shape[0], 400)
        f[:, 0] = videos.float().mean(dim=(1, 2, 3, 4))
        return f


@pytest.mark.parametrize(("protocol", "fvd"), [(None, 5.0), ("stylegan-v", 5.0), ("videogpt", 6.0)])
def test_covariance_follows_the_protocol(tmp_path, protocol, fvd):
    # Generated features {0, 2}, reference {1, 5}: ||Δμ||² = 4; biased variances 1 and 4 → FD = 4 + (1 − 2)² = 5;
    # unbiased variances 2 and 8 → FD = 4 + (√2 − √8)² = 6.
    gen = np.stack([np.full((16, 16, 16, 3), v, np.uint8) for v in (0, 2)])
    ref = np.stack([np.full((16, 16, 16, 3), v, np.uint8) for v in (1, 5)])
    path = write_generated(tmp_path / "g.h5", gen, ref, condition_frames=0)
    cfg = MetricsConfig(generated=path, metrics=("fvd",), force=True, fvd_protocol=protocol)
    res = compute_metrics(cfg, networks=Networks(fvd=_ValueDetector()))
    assert res.summaries["fvd"].mean == pytest.approx(fvd, rel=1e-9)
    name = protocol or "stylegan-v"
    d = res.to_dict()
    assert d["settings"]["fvd_protocol"] == name
    assert d["settings"]["fvd_protocol_detail"]["covariance"] == ("unbiased" if fvd == 6.0 else "biased")
    assert f"protocol {name}" in d["metrics"]["fvd"]["implementation"]


def test_unknown_protocol_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match="fvd_protocol='tf': must be one of stylegan-v, videogpt"):
        MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), fvd_protocol="tf")


@pytest.fixture
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("DNNLIB_CACHE_DIR", raising=False)
    return tmp_path / "torch_home" / "hub" / "checkpoints"


@pytest.fixture(scope="module")
def i3d_state() -> dict[str, torch.Tensor]:
    return I3D().state_dict()


def test_videogpt_file_defaults_to_the_videogpt_protocol(tmp_path, hub, i3d_state):
    wd = tmp_path / "w"
    wd.mkdir()
    torch.save(i3d_state, wd / "i3d_pretrained_400.pt")
    net = load_networks(MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), weights_dir=wd))
    assert net.fvd_protocol.name == "videogpt" and net.fvd.frames == "center-crop"
    assert net.fvd.model.Conv3d_1a_7x7.bn.eps == 1e-5 and "eps 1e-05" in net.fvd.implementation
    cfg = MetricsConfig(
        generated=tmp_path / "x.h5", metrics=("fvd",), weights_dir=wd, fvd_protocol="stylegan-v"
    )
    net = load_networks(cfg)  # the same file under StyleGAN-V's protocol: the tf.hub graph's eps, squash
    assert net.fvd_protocol.name == "stylegan-v" and net.fvd.frames == "squash"
    assert net.fvd.model.Mixed_5c.b3b.bn.eps == 1e-3


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_explicit_weights_dir_beats_a_cached_torchscript(tmp_path, hub, i3d_state):
    from test_metrics_fvd_loading import _StandIn

    hub.mkdir(parents=True)
    torch.jit.script(_StandIn()).save(str(hub / "i3d_torchscript.pt"))
    wd = tmp_path / "w"
    wd.mkdir()
    torch.save(i3d_state, wd / "i3d_pretrained_400.pt")
    net = load_networks(MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), weights_dir=wd))
    assert net.weights["fvd"][0].path == wd / "i3d_pretrained_400.pt" and net.fvd_protocol.name == "videogpt"
    # Without --weights-dir the cache's TorchScript is found, under its own protocol.
    net = load_networks(MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",)))
    assert net.weights["fvd"][0].path == hub / "i3d_torchscript.pt" and net.fvd_protocol.name == "stylegan-v"
    # videogpt cannot run on the TorchScript port (its constants are baked in): say which file it needs.
    with pytest.raises(MissingWeightsError, match=r"i3d_pretrained_400.pt \(from Google Drive .*videogpt"):
        load_networks(MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), fvd_protocol="videogpt"))
