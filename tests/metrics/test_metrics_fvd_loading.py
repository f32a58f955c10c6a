"""How FVD finds its detector: StyleGAN-V's TorchScript first, then a VideoGPT-layout I3D state dict.

The real ``i3d_torchscript.pt`` cannot be downloaded here, so a scripted stand-in with the same
call signature checks the loading and calling convention (uint8 B×C×T×H×W, keyword flags).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from metrics_helpers import natural_images, write_generated

from gevrm_cli.errors import DatasetFormatError, MissingWeightsError
from gevrm_cli.metrics.fvd import TorchScriptI3D
from gevrm_cli.metrics.run import MetricsConfig, compute_metrics, load_networks


class _StandIn(torch.nn.Module):
    def forward(self, x: torch.Tensor, rescale: bool, resize: bool, return_features: bool) -> torch.Tensor:
        if x.dtype != torch.uint8 or x.shape[1] != 3 or not (rescale and resize and return_features):
            raise RuntimeError("called unlike StyleGAN-V")
        per_channel_time = x.float().mean(dim=(3, 4)).flatten(1)  # (B, 3·T)
        return per_channel_time.repeat(1, 400)[:, :400]


@pytest.fixture
def hub(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no real dnnlib/videogpt caches


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_torchscript_detector_is_found_and_called_like_stylegan_v(tmp_path, rng, hub):
    wd = tmp_path / "w"
    wd.mkdir()
    torch.jit.script(_StandIn()).save(str(wd / "i3d_torchscript.pt"))
    ref = natural_images(rng, 20 * 16, 16, 16).reshape(20, 16, 16, 16, 3)
    gen = np.clip(ref.astype(int) + 30, 0, 255).astype(np.uint8)
    path = write_generated(tmp_path / "g.h5", gen, ref, condition_frames=0)
    res = compute_metrics(MetricsConfig(generated=path, metrics=("fvd", "fvd_pair"), weights_dir=wd))
    fvd = res.summaries["fvd"]
    assert "i3d_torchscript.pt" in fvd.implementation and fvd.mean > 0 and fvd.n == 20
    assert (
        res.weights["fvd"][0]["file"] == "i3d_torchscript.pt" and res.weights["fvd"][0]["verified"] is False
    )
    assert res.summaries["fvd_pair"].mean > 0


def test_videogpt_state_dict_is_the_fallback(tmp_path, hub):
    from gevrm_cli.metrics.fvd import I3D, OwnI3DDetector

    wd = tmp_path / "w"
    wd.mkdir()
    torch.save(I3D().state_dict(), wd / "i3d_pretrained_400.pt")
    net = load_networks(MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), weights_dir=wd))
    assert (
        isinstance(net.fvd, OwnI3DDetector) and net.weights["fvd"][0].spec.filename == "i3d_pretrained_400.pt"
    )


def test_no_detector_names_both_files(tmp_path, hub):
    with pytest.raises(MissingWeightsError) as e:
        load_networks(
            MetricsConfig(generated=tmp_path / "x.h5", metrics=("fvd",), weights_dir=tmp_path / "none")
        )
    msg = str(e.value)
    assert "i3d_torchscript.pt (or i3d_pretrained_400.pt" in msg and "dropbox.com" in msg
    assert "_i3d_torchscript.pt" in msg  # the dnnlib cache glob was searched too


def test_torchscript_garbage_is_one_line(tmp_path):
    bad = tmp_path / "i3d_torchscript.pt"
    bad.write_bytes(b"not torchscript")
    with pytest.raises(DatasetFormatError, match="i3d_torchscript.pt: cannot be loaded as TorchScript"):
        TorchScriptI3D(bad)
