"""Rectified flow: timestep transform (short clips), masked loss, exact sampler, CFG null path, overfitting."""

from __future__ import annotations

import itertools

import pytest
import torch

from gevrm_cli.models.flow import FlowConfig, RectifiedFlow, timestep_transform
from gevrm_cli.models.stdit import STDiT3, STDiTConfig

torch.set_num_threads(1)


class Oracle(torch.nn.Module):
    """Exact velocity towards a known x0: v = (x0 - z) / s. Records what it was called with."""

    def __init__(self, x0: torch.Tensor) -> None:
        super().__init__()
        self.x0, self.calls = x0, []

    def forward(self, z, t, y, y_mask, fps, x_mask=None, pixel_size=None, y_drop=None):
        self.calls.append(dict(t=t.clone(), x_mask=None if x_mask is None else x_mask.clone()))
        s = (t / 1000).view(-1, 1, 1, 1, 1)
        return (self.x0.repeat(z.shape[0] // self.x0.shape[0], 1, 1, 1, 1) - z) / s


def test_timestep_transform_reference_values() -> None:
    t = torch.tensor([500.0])
    # opensora.md §3.2: 240x426 at 51 frames (15 latents): r = 2.419 -> s' = 0.707; 256² image: 0.333
    assert timestep_transform(t, 15, (240, 426)).item() == pytest.approx(707.5, abs=0.5)
    assert timestep_transform(t, 5, (256, 256)).item() == pytest.approx(527.9, abs=0.5)
    assert timestep_transform(t, 1, (256, 256)).item() == pytest.approx(333.3, abs=0.5)


def test_timestep_transform_uses_true_latent_length_for_short_clips() -> None:
    """Upstream's num_frames // 17 * 5 is 0 for 2..16 frames (all t -> 0); ours uses the latent length."""
    flow = RectifiedFlow(FlowConfig())
    z = torch.zeros(1, 4, 3, 32, 32)  # 9 pixel frames -> 3 latents, 256x256
    t = flow.transform(torch.tensor([500.0]), z)
    r = (256 * 256) ** 0.5 / 512 * 3**0.5
    assert t.item() == pytest.approx(1000 * r * 0.5 / (1 + (r - 1) * 0.5))
    assert t.item() > 400  # not collapsed to 0
    steps = flow.timesteps(10, z)
    assert all(a > b for a, b in itertools.pairwise(steps)) and steps[0].item() == pytest.approx(1000.0)


def test_sampler_is_exact_for_the_true_velocity() -> None:
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 4, 3, 4, 4, generator=g)
    flow = RectifiedFlow(FlowConfig())
    calls: list[tuple[int, int]] = []
    z = flow.sample(Oracle(x0), torch.randn(2, 4, 3, 4, 4, generator=g), torch.zeros(2, 3, 5), torch.ones(2, 3),
                    fps=torch.tensor([30.0]), steps=7, cfg_scale=1.0,
                    on_step=lambda done, total: calls.append((done, total)))  # fmt: skip
    torch.testing.assert_close(z, x0)
    assert calls == [(i, 7) for i in range(1, 8)]  # the caller's progress hook: once per Euler step


def test_conditioning_frames_are_reimposed_and_flagged() -> None:
    g = torch.Generator().manual_seed(1)
    x0, ref = torch.randn(1, 4, 3, 2, 2, generator=g), torch.randn(1, 4, 3, 2, 2, generator=g)
    oracle = Oracle(x0)
    cond_mask = torch.tensor([[0.0, 1.0, 1.0]])
    z = RectifiedFlow(FlowConfig()).sample(
        oracle, torch.randn(1, 4, 3, 2, 2, generator=g), torch.zeros(1, 3, 5), torch.ones(1, 3),
        fps=torch.tensor([30.0]), steps=5, cfg_scale=1.0, cond_latents=ref, cond_mask=cond_mask,
    )  # fmt: skip
    torch.testing.assert_close(z[:, :, 0], ref[:, :, 0], rtol=0, atol=0)
    torch.testing.assert_close(z[:, :, 1:], x0[:, :, 1:])
    assert all(c["x_mask"].tolist() == [[False, True, True]] for c in oracle.calls)


def test_cfg_scale_one_is_conditional_only_and_zero_is_null_only() -> None:
    torch.manual_seed(0)
    model = STDiT3(STDiTConfig.from_preset("tiny")).eval()
    g = torch.Generator().manual_seed(2)
    noise, y = torch.randn(2, 4, 2, 4, 4, generator=g), torch.randn(2, 16, 32, generator=g)
    y_mask = torch.ones(2, 16, dtype=torch.bool)
    y_mask[:, 5:] = False
    fps, flow = torch.tensor([30.0]), RectifiedFlow(FlowConfig())

    def manual(y_used: torch.Tensor) -> torch.Tensor:  # plain conditional Euler loop
        z, ts = noise.clone(), flow.timesteps(4, noise)
        for i, t in enumerate(ts):
            dt = (t - ts[i + 1]) / 1000 if i + 1 < len(ts) else t / 1000
            z = z + model(z, t.expand(2), y_used, y_mask, fps=fps)[:, :4] * dt
        return z

    kw = dict(fps=fps, steps=4)
    torch.testing.assert_close(flow.sample(model, noise, y, y_mask, cfg_scale=1.0, **kw), manual(y))
    null = model.null_caption(2, 16)
    torch.testing.assert_close(flow.sample(model, noise, y, y_mask, cfg_scale=0.0, **kw), manual(null))
    guided = flow.sample(model, noise, y, y_mask, cfg_scale=7.0, **kw)
    assert not torch.allclose(guided, manual(y))


def test_loss_ignores_conditioning_frames() -> None:
    x0 = torch.randn(1, 4, 3, 2, 2)
    flow = RectifiedFlow(FlowConfig())

    class Fixed(torch.nn.Module):
        def __init__(self, out: torch.Tensor) -> None:
            super().__init__()
            self.out = out

        def forward(self, *a, **k):
            return self.out

    kw = dict(
        y=torch.zeros(1, 3, 5), y_mask=torch.ones(1, 3), fps=torch.tensor([30.0]), t=torch.tensor([400.0])
    )
    x_mask = torch.tensor([[False, True, True]])
    out = torch.zeros(1, 8, 3, 2, 2)
    a = flow.training_losses(Fixed(out), x0, x_mask=x_mask, generator=torch.Generator().manual_seed(0), **kw)
    out2 = out.clone()
    out2[:, :, 0] = 1e4  # garbage on the conditioning frame and on the unused σ channels
    out2[:, 4:] = -1e4
    b = flow.training_losses(Fixed(out2), x0, x_mask=x_mask, generator=torch.Generator().manual_seed(0), **kw)
    torch.testing.assert_close(a, b)
    assert a.shape == (1,)


def test_training_inputs_keep_conditioning_frames_clean() -> None:
    x0 = torch.randn(2, 4, 3, 2, 2)
    oracle = Oracle(x0)
    seen = {}

    class Spy(torch.nn.Module):
        def forward(self, x, t, *a, **k):
            seen["x"], seen["y_drop"] = x.clone(), k.get("y_drop")
            return oracle(x, t, None, None, None)

    spy = Spy().train()
    x_mask = torch.tensor([[False, True, True], [True, True, True]])
    flow = RectifiedFlow(FlowConfig())
    flow.training_losses(spy, x0, torch.zeros(2, 3, 5), torch.ones(2, 3), fps=torch.tensor([30.0]), x_mask=x_mask,
                         generator=torch.Generator().manual_seed(0), dropout_prob=1.0)  # fmt: skip
    torch.testing.assert_close(seen["x"][0, :, 0], x0[0, :, 0])
    assert not torch.allclose(seen["x"][1, :, 0], x0[1, :, 0])
    assert seen["y_drop"].tolist() == [True, True]


def test_logit_normal_timesteps_are_seeded_and_centered() -> None:
    flow = RectifiedFlow(FlowConfig(use_timestep_transform=False))
    a = flow.sample_timesteps(4000, torch.Generator().manual_seed(0), torch.device("cpu"))
    b = flow.sample_timesteps(4000, torch.Generator().manual_seed(0), torch.device("cpu"))
    torch.testing.assert_close(a, b)
    assert a.min() > 0 and a.max() < 1000 and abs(a.median().item() - 500) < 30


def test_tiny_stdit_overfits_one_conditioned_clip() -> None:
    """Loss falls >= 10x in 150 steps; sampling from fresh noise reproduces the clip (MSE < 0.1 vs var ≈ 1).

    The clip is two latent frames with frame 0 given (the planner's use); no timestep transform so
    the tiny 4x4 latent is not pushed to t ≈ 0.
    """
    torch.manual_seed(0)
    model = STDiT3(STDiTConfig.from_preset("tiny", class_dropout_prob=0.0))
    flow = RectifiedFlow(FlowConfig(use_timestep_transform=False))
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(1, 4, 2, 4, 4, generator=g)
    y, y_mask = torch.randn(1, 16, 32, generator=g), torch.ones(1, 16, dtype=torch.bool)
    b, fps = 8, torch.tensor([30.0])
    x_mask = torch.tensor([[False, True]]).expand(b, -1)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = flow.training_losses(
            model, x0.expand(b, -1, -1, -1, -1), y.expand(b, -1, -1), y_mask.expand(b, -1),
            fps=fps, x_mask=x_mask, generator=g,
        ).mean()  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert last < first / 10, (first, last)
    model.eval()
    n = 4
    z = flow.sample(
        model, torch.randn(n, 4, 2, 4, 4, generator=g), y.expand(n, -1, -1), y_mask.expand(n, -1), fps=fps,
        steps=16, cfg_scale=1.0, cond_latents=x0.expand(n, -1, -1, -1, -1), cond_mask=torch.tensor([[0.0, 1.0]] * n),
    )  # fmt: skip
    mse = ((z - x0)[:, :, 1] ** 2).mean().item()
    assert mse < 0.1, mse
