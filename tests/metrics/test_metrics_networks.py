"""Architecture tests: state dicts built from the *published* key names and shapes load strictly.

The expected layouts are restated here independently of the modules (torchvision's Inception3 /
AlexNet block tables, lpips' alex.pth, piergiaj's InceptionI3d channel table), with random values.
"""

from __future__ import annotations

import pytest
import torch

from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.metrics.fid import FIDInceptionV3
from gevrm_cli.metrics.fvd import I3D, I3DConfig
from gevrm_cli.metrics.lpips import LPIPS, lpips_from_state_dicts
from gevrm_cli.metrics.weights import load_strict


def _conv_bn(name: str, cout: int, cin: int, kh: int, kw: int, nbt: bool) -> dict[str, tuple[int, ...]]:
    d = {f"{name}.conv.weight": (cout, cin, kh, kw)}
    for k in ("weight", "bias", "running_mean", "running_var"):
        d[f"{name}.bn.{k}"] = (cout,)
    if nbt:
        d[f"{name}.bn.num_batches_tracked"] = ()
    return d


def published_inception_shapes(nbt: bool = False) -> dict[str, tuple[int, ...]]:
    """pt_inception-2015-12-05-6726825d.pth: torchvision inception_v3(num_classes=1008, aux_logits=False)."""
    s: dict[str, tuple[int, ...]] = {}

    def c(name, cout, cin, kh, kw=None):
        s.update(_conv_bn(name, cout, cin, kh, kh if kw is None else kw, nbt))

    c("Conv2d_1a_3x3", 32, 3, 3), c("Conv2d_2a_3x3", 32, 32, 3), c("Conv2d_2b_3x3", 64, 32, 3)
    c("Conv2d_3b_1x1", 80, 64, 1), c("Conv2d_4a_3x3", 192, 80, 3)
    for name, cin, pf in (("Mixed_5b", 192, 32), ("Mixed_5c", 256, 64), ("Mixed_5d", 288, 64)):
        c(f"{name}.branch1x1", 64, cin, 1)
        c(f"{name}.branch5x5_1", 48, cin, 1), c(f"{name}.branch5x5_2", 64, 48, 5)
        c(f"{name}.branch3x3dbl_1", 64, cin, 1), c(f"{name}.branch3x3dbl_2", 96, 64, 3)
        c(f"{name}.branch3x3dbl_3", 96, 96, 3), c(f"{name}.branch_pool", pf, cin, 1)
    c("Mixed_6a.branch3x3", 384, 288, 3), c("Mixed_6a.branch3x3dbl_1", 64, 288, 1)
    c("Mixed_6a.branch3x3dbl_2", 96, 64, 3), c("Mixed_6a.branch3x3dbl_3", 96, 96, 3)
    for name, c7 in (("Mixed_6b", 128), ("Mixed_6c", 160), ("Mixed_6d", 160), ("Mixed_6e", 192)):
        c(f"{name}.branch1x1", 192, 768, 1)
        (
            c(f"{name}.branch7x7_1", c7, 768, 1),
            c(f"{name}.branch7x7_2", c7, c7, 1, 7),
            c(f"{name}.branch7x7_3", 192, c7, 7, 1),
        )
        c(f"{name}.branch7x7dbl_1", c7, 768, 1), c(f"{name}.branch7x7dbl_2", c7, c7, 7, 1)
        c(f"{name}.branch7x7dbl_3", c7, c7, 1, 7), c(f"{name}.branch7x7dbl_4", c7, c7, 7, 1)
        c(f"{name}.branch7x7dbl_5", 192, c7, 1, 7), c(f"{name}.branch_pool", 192, 768, 1)
    c("Mixed_7a.branch3x3_1", 192, 768, 1), c("Mixed_7a.branch3x3_2", 320, 192, 3)
    c("Mixed_7a.branch7x7x3_1", 192, 768, 1), c("Mixed_7a.branch7x7x3_2", 192, 192, 1, 7)
    c("Mixed_7a.branch7x7x3_3", 192, 192, 7, 1), c("Mixed_7a.branch7x7x3_4", 192, 192, 3)
    for name, cin in (("Mixed_7b", 1280), ("Mixed_7c", 2048)):
        c(f"{name}.branch1x1", 320, cin, 1), c(f"{name}.branch3x3_1", 384, cin, 1)
        c(f"{name}.branch3x3_2a", 384, 384, 1, 3), c(f"{name}.branch3x3_2b", 384, 384, 3, 1)
        c(f"{name}.branch3x3dbl_1", 448, cin, 1), c(f"{name}.branch3x3dbl_2", 384, 448, 3)
        c(f"{name}.branch3x3dbl_3a", 384, 384, 1, 3), c(f"{name}.branch3x3dbl_3b", 384, 384, 3, 1)
        c(f"{name}.branch_pool", 192, cin, 1)
    s["fc.weight"], s["fc.bias"] = (1008, 2048), (1008,)
    return s


def _random(shapes: dict[str, tuple[int, ...]], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shp in shapes.items():
        if k.endswith("num_batches_tracked"):
            out[k] = torch.tensor(0)
        elif k.startswith("classifier."):  # AlexNet's classifier is dropped by LPIPS: values irrelevant
            out[k] = torch.zeros(shp)
        elif k.endswith("running_var"):
            out[k] = torch.rand(shp, generator=g) + 0.5
        else:
            out[k] = torch.randn(shp, generator=g) * 0.05
    return out


@pytest.mark.parametrize("nbt", [False, True])
def test_fid_inception_loads_published_layout_strictly(nbt):
    shapes = published_inception_shapes(nbt)
    assert len([k for k in shapes if not k.endswith("num_batches_tracked")]) == 472
    # torchvision's inception_v3 has 27,161,264 parameters; minus AuxLogits, with fc 2048→1008:
    n_params = sum(
        torch.Size(v).numel()
        for k, v in shapes.items()
        if not k.endswith(("running_mean", "running_var", "tracked"))
    )
    assert n_params == 27_161_264 - 3_326_696 + 16_392
    m = FIDInceptionV3(dims=64)
    load_strict(m, _random(shapes), "pt_inception.pth", "pytorch-fid InceptionV3")
    assert set(m.state_dict()) == set(published_inception_shapes(True))
    with torch.no_grad():
        assert m(torch.rand(2, 3, 40, 50)).shape == (2, 64)


def test_fid_inception_pool3_is_2048():
    m = FIDInceptionV3(dims=2048).eval()
    with torch.no_grad():
        assert m(torch.rand(1, 3, 32, 32)).shape == (1, 2048)


def test_wrong_state_dict_is_one_clear_error():
    shapes = published_inception_shapes()
    sd = _random(shapes)
    sd["Mixed_7c.branch_pool.conv.weight"] = torch.zeros(192, 1280, 1, 1)
    del sd["fc.bias"]
    with pytest.raises(
        DatasetFormatError,
        match=r"w\.pth: not a pytorch-fid InceptionV3 state dict: 1 missing keys \(e\.g\. fc\.bias\).*shape",
    ):
        load_strict(FIDInceptionV3(), sd, "w.pth", "pytorch-fid InceptionV3")


def published_alexnet_shapes() -> dict[str, tuple[int, ...]]:
    """alexnet-owt-7be5be79.pth (torchvision AlexNet, 61,100,840 parameters)."""
    convs = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}
    s: dict[str, tuple[int, ...]] = {}
    for i, (co, ci, k) in convs.items():
        s[f"features.{i}.weight"], s[f"features.{i}.bias"] = (co, ci, k, k), (co,)
    for i, (co, ci) in {1: (4096, 9216), 4: (4096, 4096), 6: (1000, 4096)}.items():
        s[f"classifier.{i}.weight"], s[f"classifier.{i}.bias"] = (co, ci), (co,)
    return s


LPIPS_LIN_SHAPES = {f"lin{k}.model.1.weight": (1, c, 1, 1) for k, c in enumerate((64, 192, 384, 256, 256))}


def test_lpips_loads_alexnet_and_lin_layers_strictly():
    alex = published_alexnet_shapes()
    assert sum(torch.Size(v).numel() for v in alex.values()) == 61_100_840
    lin = {k: torch.rand(v) for k, v in LPIPS_LIN_SHAPES.items()}
    alex_sd = _random(alex)
    m = lpips_from_state_dicts(alex_sd, lin)
    assert set(m.state_dict()) == {k for k in alex if k.startswith("features.")} | set(LPIPS_LIN_SHAPES)
    torch.testing.assert_close(m.lin2.model[1].weight, lin["lin2.model.1.weight"])
    x = torch.rand(3, 3, 64, 64) * 2 - 1
    with torch.no_grad():
        assert m(x, x.flip(0)).shape == (3,)
    bad = dict(lin)
    bad["lin5.model.1.weight"] = torch.rand(1, 8, 1, 1)
    with pytest.raises(DatasetFormatError, match="unexpected keys"):
        lpips_from_state_dicts(alex_sd, bad)
    assert isinstance(m, LPIPS)


def published_i3d_shapes(nbt: bool = False) -> dict[str, tuple[int, ...]]:
    """piergiaj/pytorch-i3d InceptionI3d(400) — the layout of VideoGPT's i3d_pretrained_400.pt."""
    s: dict[str, tuple[int, ...]] = {}

    def unit(name, cout, cin, k):
        s[f"{name}.conv3d.weight"] = (cout, cin, k, k, k)
        for b in ("weight", "bias", "running_mean", "running_var"):
            s[f"{name}.bn.{b}"] = (cout,)
        if nbt:
            s[f"{name}.bn.num_batches_tracked"] = ()

    unit("Conv3d_1a_7x7", 64, 3, 7), unit("Conv3d_2b_1x1", 64, 64, 1), unit("Conv3d_2c_3x3", 192, 64, 3)
    mixed = [
        ("Mixed_3b", 192, (64, 96, 128, 16, 32, 32)),
        ("Mixed_3c", 256, (128, 128, 192, 32, 96, 64)),
        ("Mixed_4b", 480, (192, 96, 208, 16, 48, 64)),
        ("Mixed_4c", 512, (160, 112, 224, 24, 64, 64)),
        ("Mixed_4d", 512, (128, 128, 256, 24, 64, 64)),
        ("Mixed_4e", 512, (112, 144, 288, 32, 64, 64)),
        ("Mixed_4f", 528, (256, 160, 320, 32, 128, 128)),
        ("Mixed_5b", 832, (256, 160, 320, 32, 128, 128)),
        ("Mixed_5c", 832, (384, 192, 384, 48, 128, 128)),
    ]
    for name, cin, c in mixed:
        (
            unit(f"{name}.b0", c[0], cin, 1),
            unit(f"{name}.b1a", c[1], cin, 1),
            unit(f"{name}.b1b", c[2], c[1], 3),
        )
        (
            unit(f"{name}.b2a", c[3], cin, 1),
            unit(f"{name}.b2b", c[4], c[3], 3),
            unit(f"{name}.b3b", c[5], cin, 1),
        )
    s["logits.conv3d.weight"], s["logits.conv3d.bias"] = (400, 1024, 1, 1, 1), (400,)
    return s


@pytest.mark.parametrize("nbt", [False, True])
def test_i3d_loads_piergiaj_layout_strictly(nbt):
    shapes = published_i3d_shapes(nbt)
    m = I3D()
    load_strict(m, _random(shapes), "i3d_pretrained_400.pt", "I3D")
    assert set(m.state_dict()) == set(published_i3d_shapes(True))


def test_i3d_output_is_400d_time_average():
    m = I3D(I3DConfig(width=0.125)).eval()
    with torch.no_grad():
        assert m(torch.rand(2, 3, 16, 224, 224) * 2 - 1).shape == (2, 400)
        with pytest.raises(ValueError, match="too small"):
            m(torch.zeros(1, 3, 8, 224, 224))  # fewer than 9 frames cannot fill the 2-frame average pool
    with pytest.raises(ValueError, match="width"):
        I3DConfig(width=0)


def test_load_lpips_from_a_weights_dir_is_differentiable(tmp_path, monkeypatch):
    # The VAE trainer uses load_lpips as a perceptual loss: gradients must reach the input.
    from gevrm_cli.metrics.lpips import load_lpips, random_lpips

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    sd = random_lpips(1).state_dict()
    torch.save(
        {k: v for k, v in sd.items() if k.startswith("features.")}, tmp_path / "alexnet-owt-7be5be79.pth"
    )
    torch.save({k: v for k, v in sd.items() if k.startswith("lin")}, tmp_path / "alex.pth")
    m = load_lpips(tmp_path, verify=False)
    x = (torch.rand(2, 3, 32, 32) * 2 - 1).requires_grad_(True)
    m(x, torch.zeros(2, 3, 32, 32)).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
