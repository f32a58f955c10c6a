"""Goal-guided diffusion policy: β schedule, loss, sampler, overfitting, save → load."""

from __future__ import annotations

import math

import pytest
import torch
from policy_helpers import tiny_config, tiny_data
from safetensors.torch import load_file, save_file

from gevrm_cli.config import from_dict, to_dict
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy, ScoreNetwork, cosine_beta_schedule
from gevrm_cli.policies.gevrm.networks import preprocess_images


def test_cosine_schedule_matches_the_formula():
    betas = cosine_beta_schedule(20)
    s = 0.008

    def f(t: float) -> float:
        return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2

    for k in range(20):
        expected = min(max(1 - f((k + 1) / 20) / f(k / 20), 0.0), 0.999)
        assert abs(float(betas[k]) - expected) < 1e-12
    # Values quoted in bridge_policy.md B.2.
    assert abs(float(betas[0]) - 0.00799) < 1e-5 and float(betas[-1]) == pytest.approx(0.999)
    abar = torch.cumprod(1 - betas, 0)
    assert abs(float(abar[0]) - 0.99201) < 1e-5 and abs(float(abar[-1]) - 5.6e-6) < 1e-6


def test_default_score_network_input_is_z_zhat_time_and_chunk():
    m = DiffusionPolicy(
        PolicyModelConfig(encoder=ResNetConfig(depths=(1, 1, 1, 1), base_width=16), image_size=32)
    )
    # time features 32 + z 128 + ẑ 128 + chunk 4·7 = 316 inputs, hidden 256, 3 blocks.
    assert m.score.net.inp.in_features == 32 + 2 * 128 + 28 and m.score.net.inp.out_features == 256
    assert len(m.score.net.blocks) == 3 and m.alignment.prototypes.weight.shape == (3000, 128)
    assert m.goal_encoder is not None  # separate f_ψ and f_ψ'


def test_loss_combines_bc_and_state_alignment():
    torch.manual_seed(0)
    o, g, a = tiny_data()
    m = DiffusionPolicy(tiny_config(sa_lambda=0.5))
    torch.manual_seed(1)
    loss, info = m(o, g, a)
    assert loss.item() == pytest.approx(info["bc_loss"].item() + 0.5 * info["sa_loss"].item(), rel=1e-5)
    no_sa = DiffusionPolicy(tiny_config(sa_lambda=0.0))
    assert no_sa.alignment is None
    loss0, info0 = no_sa(o, g, a)
    assert "sa_loss" not in info0 and loss0.item() == pytest.approx(info0["bc_loss"].item())
    with pytest.raises(ValueError, match="actions"):
        m(o, g, a[:, :1])


def test_sampler_clips_and_respaces():
    torch.manual_seed(0)
    m = DiffusionPolicy(tiny_config()).eval()
    o, g, _ = tiny_data()
    x = m.sample(o, g, generator=torch.Generator().manual_seed(0))
    assert x.shape == (8, 2, 7) and float(x.abs().max()) <= 2.0
    ts, betas, abars = m._schedule(5)
    assert ts.tolist() == [0, 5, 10, 14, 19]
    torch.testing.assert_close(
        torch.cumprod(1 - betas, 0)[:-1], abars[:-1], rtol=1e-4, atol=1e-6
    )  # last β clipped
    a = m.sample(o, g, steps=5, generator=torch.Generator().manual_seed(3))
    b = m.sample(o, g, steps=5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)  # explicit generator → reproducible


def test_sampler_recovers_the_data_point_under_the_ideal_denoiser():
    """With one training action c, the optimal ε̂ is (x − √ᾱ c)/√(1 − ᾱ); Eq. 6 must then return c."""
    m = DiffusionPolicy(tiny_config()).eval()
    c = torch.tensor([0.5, -0.3, 0.9, 0.0, 0.1, -0.8, 1.0]).expand(2, 7)

    class Ideal(torch.nn.Module):
        def forward(self, cond, x, k):
            abar = m.alpha_bars[k].view(-1, 1, 1)
            return (x - abar.sqrt() * c) / (1 - abar).sqrt()

    m.score = Ideal()
    o = torch.rand(3, 3, 16, 16)
    for clip_target in ("sample", "x0"):
        m.config.score.clip_target = clip_target
        for steps in (None, 5):
            for temperature in (0.0, 1.0):
                x = m.sample(
                    o, o, steps=steps, temperature=temperature, generator=torch.Generator().manual_seed(0)
                )
                torch.testing.assert_close(x, c.expand(3, 2, 7), atol=1e-5, rtol=0)


def test_the_prepared_denoiser_equals_the_score_network():
    torch.manual_seed(0)
    net = ScoreNetwork(10, 4, 7, ScoreNetConfig(hidden_dim=16, num_blocks=2)).eval()
    cond, x, ks = torch.randn(3, 10), torch.randn(3, 4, 7), torch.tensor([0, 7, 19])
    eps = net.prepared(cond, ks)
    for i, k in enumerate(ks):
        torch.testing.assert_close(eps(x, i), net(cond, x, k.expand(3)), atol=1e-5, rtol=1e-5)


def test_noise_samples_share_one_encoder_pass():
    """noise_samples=n: the loss sees B·n noise draws but encodes each image once."""
    torch.manual_seed(0)
    mm = DiffusionPolicy(tiny_config(score=ScoreNetConfig(hidden_dim=32, num_blocks=1, noise_samples=4)))
    calls = []
    mm.encoder.register_forward_hook(lambda *a: calls.append(a[1][0].shape[0]))
    seen = []
    mm.score.register_forward_hook(lambda mod, inp, out: seen.append(inp[1].shape[0]))
    og, gg, ag = tiny_data(n=3)
    mm(og, gg, ag)
    assert calls == [3] and seen == [12]
    with pytest.raises(ValueError, match="noise_samples"):
        ScoreNetConfig(noise_samples=0)


def test_overfits_a_tiny_dataset_then_save_load_gives_same_actions(tmp_path):
    torch.manual_seed(0)
    o, g, a = tiny_data()
    o, g, a = o.repeat(4, 1, 1, 1), g.repeat(4, 1, 1, 1), a.repeat(4, 1, 1)  # more noise draws per step
    m = DiffusionPolicy(tiny_config())
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / 300)
    for _ in range(300):
        loss, _ = m(o, g, a)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    m.eval()
    pred = m.sample(o[:8], g[:8], temperature=0.0, generator=torch.Generator().manual_seed(0))
    # Expert actions span [-1, 1]; measured error ≈ 0.006 mean, 0.02 max.
    assert (pred - a[:8]).abs().mean() < 0.05 and (pred - a[:8]).abs().max() < 0.2
    noisy = m.sample(o[:8], g[:8], temperature=1.0, generator=torch.Generator().manual_seed(0))
    assert (noisy - a[:8]).abs().mean() < 0.1

    save_file(m.state_dict(), str(tmp_path / "model.safetensors"))
    cfg = from_dict(PolicyModelConfig, to_dict(m.config))
    m2 = build_policy_model(cfg)
    m2.load_state_dict(load_file(str(tmp_path / "model.safetensors")))
    m2.eval()
    again = m2.sample(o[:8], g[:8], temperature=1.0, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, noisy)


def test_preprocess_images_from_uint8():
    x = torch.randint(0, 256, (2, 24, 24, 3), dtype=torch.uint8)
    y = preprocess_images(x, 16)
    assert y.shape == (2, 3, 16, 16) and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    with pytest.raises(ValueError, match="uint8"):
        preprocess_images(x[0], 16)


def test_state_diffusion_has_no_encoders_and_overfits_a_lowdim_batch():
    """kind=state_diffusion: the DDPM head on lowdim inputs only; on 8 fixed samples the loss falls 3x."""
    torch.manual_seed(0)
    cfg = PolicyModelConfig(
        kind="state_diffusion",
        lowdim=["robot_obs"],
        score=ScoreNetConfig(hidden_dim=64, num_blocks=2, diffusion_steps=10),
        horizon=2,
    )
    m = DiffusionPolicy(cfg)
    assert not m.uses_images and m.encoder is None and m.cond_dim == 18
    low, acts = torch.rand(8, 18), torch.rand(8, 2, 7) * 2 - 1
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(400):
        loss, _ = m(None, None, acts, lowdim=low)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert sum(losses[-50:]) / 50 < sum(losses[:20]) / 20 / 3
    with pytest.raises(ValueError, match="needs lowdim"):
        PolicyModelConfig(kind="state_diffusion")
