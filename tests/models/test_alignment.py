"""State alignment: Sinkhorn marginals, swapped loss, prototype freezing, queue, and learning."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gevrm_cli.models.alignment import AlignmentConfig, StateAlignment, sinkhorn
from gevrm_cli.models.resnet import ResNetConfig, ResNetEncoder


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: intra-op threads only oversubscribe them for these tiny models.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _unit(b: int, d: int, seed: int) -> torch.Tensor:
    return F.normalize(torch.randn(b, d, generator=torch.Generator().manual_seed(seed)), dim=1)


@pytest.mark.parametrize(("b", "k"), [(64, 16), (32, 300)])
def test_sinkhorn_marginals_are_uniform(b, k):
    scores = _unit(b, 8, 0) @ _unit(k, 8, 1).t()
    q = sinkhorn(scores, eps=0.05, iters=50)
    torch.testing.assert_close(q.sum(1), torch.ones(b), atol=1e-5, rtol=0)  # each sample: a distribution
    torch.testing.assert_close(
        q.sum(0), torch.full((k,), b / k), atol=1e-3 * b / k, rtol=0.02
    )  # equipartition
    # SwAV's 3 iterations: samples exact, prototypes far closer to uniform than a plain softmax.
    q3 = sinkhorn(scores, 0.05, 3)
    torch.testing.assert_close(q3.sum(1), torch.ones(b), atol=1e-5, rtol=0)
    soft = torch.softmax(scores / 0.05, dim=1).sum(0)
    assert (q3.sum(0) - b / k).abs().max() < 0.5 * (soft - b / k).abs().max()


def test_sinkhorn_is_stable_for_tiny_eps():
    scores = _unit(16, 4, 2) @ _unit(8, 4, 3).t()
    q = sinkhorn(scores, eps=1e-4, iters=3)
    assert torch.isfinite(q).all()


def test_loss_is_the_swapped_cross_entropy_of_eq3():
    sa = StateAlignment(8, AlignmentConfig(num_prototypes=10, freeze_prototypes_steps=0)).eval()
    z, zh = _unit(12, 8, 4), _unit(12, 8, 5)
    loss, info = sa(z, zh)
    w = F.normalize(sa.prototypes.weight, dim=1)
    qs, qt = sinkhorn(z @ w.t()), sinkhorn(zh @ w.t())
    ps, pt = F.log_softmax(z @ w.t() / 0.1, 1), F.log_softmax(zh @ w.t() / 0.1, 1)
    expected = -(qs * pt).sum(1).mean() - (qt * ps).sum(1).mean()
    torch.testing.assert_close(loss, expected)
    assert 0.0 <= float(info["sa_agreement"]) <= 1.0


def test_prototypes_frozen_then_trained_and_renormalised():
    sa = StateAlignment(8, AlignmentConfig(num_prototypes=10, freeze_prototypes_steps=2)).train()
    with torch.no_grad():
        sa.prototypes.weight.mul_(3.0)
    z, zh = _unit(12, 8, 6).requires_grad_(), _unit(12, 8, 7)
    for step in range(3):
        sa.zero_grad()
        loss, _ = sa(z, zh)
        loss.backward()
        torch.testing.assert_close(sa.prototypes.weight.norm(dim=1), torch.ones(10))  # re-normalised
        g = sa.prototypes.weight.grad
        if step < 2:
            assert g is not None and float(g.abs().max()) == 0.0  # frozen: exact zero gradient
        else:
            assert float(g.abs().max()) > 0.0
    assert int(sa.num_updates) == 3 and z.grad is not None


def test_queue_fills_fifo_and_only_current_rows_are_targets():
    sa = StateAlignment(
        4, AlignmentConfig(num_prototypes=6, queue_length=5, freeze_prototypes_steps=0)
    ).train()
    a, b = _unit(3, 4, 8), _unit(3, 4, 9)
    sa(a, b)
    assert int(sa.queue_filled) == 3
    torch.testing.assert_close(sa.queue[0, :3], a)
    c = _unit(3, 4, 10)
    loss, _ = sa(c, b)
    assert int(sa.queue_filled) == 5 and torch.isfinite(loss)
    torch.testing.assert_close(sa.queue[0, :3], c)  # newest first
    torch.testing.assert_close(sa.queue[0, 3:5], a[:2])


def _trajectories(n_traj: int, length: int, size: int, seed: int) -> torch.Tensor:
    """Each trajectory: its own background colour; a bright square moves along it. (N, L, 3, S, S)."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(n_traj, length, 3, size, size)
    colours = torch.rand(n_traj, 3, generator=g)
    for i in range(n_traj):
        for t in range(length):
            img = colours[i].view(3, 1, 1).expand(3, size, size).clone()
            r = (t * 2) % (size - 4)
            img[:, r : r + 4, r : r + 4] = 1.0
            out[i, t] = img + 0.05 * torch.rand(3, size, size, generator=g)
    return out.clamp(0, 1)


def _agreement(enc, genc, sa, frames):
    """Cluster-assignment agreement for (current, goal) pairs of the same vs different trajectories."""
    n, length = frames.shape[:2]
    with torch.no_grad():
        cur = sa.assign(F.normalize(enc(frames[:, 0]), dim=1))
        goal = sa.assign(F.normalize(genc(frames[:, length - 1]), dim=1))
    same = (cur == goal).float().mean()
    diff = (cur.view(-1, 1) == goal.view(1, -1)).float()
    diff = (diff.sum() - diff.diag().sum()) / (n * (n - 1))
    return float(same), float(diff)


def test_sa_learns_to_cluster_current_and_goal_of_the_same_trajectory():
    torch.manual_seed(0)
    frames = _trajectories(n_traj=16, length=6, size=12, seed=0)
    cfg = ResNetConfig(depths=(1,), base_width=16)
    enc, genc = ResNetEncoder(cfg), ResNetEncoder(cfg)
    sa = StateAlignment(16, AlignmentConfig(num_prototypes=32, freeze_prototypes_steps=5))
    same0, diff0 = _agreement(enc, genc, sa.eval(), frames)
    sa.train()
    opt = torch.optim.Adam([*enc.parameters(), *genc.parameters(), *sa.parameters()], lr=3e-3)
    g = torch.Generator().manual_seed(1)
    losses = []
    for _ in range(60):
        i = torch.randperm(16, generator=g)  # a batch holds every trajectory once
        t = torch.randint(0, 5, (16,), generator=g)
        dt = 1 + (torch.rand(16, generator=g) * (5 - t)).long()  # goal: a future frame of the same trajectory
        loss, _ = sa(F.normalize(enc(frames[i, t]), dim=1), F.normalize(genc(frames[i, t + dt]), dim=1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.6 * first, (first, last)
    # Measured over seeds 0-5: same-trajectory agreement 0.56-0.81, different 0.00-0.03 after training.
    same, diff = _agreement(enc, genc, sa.eval(), frames)
    assert same >= 0.5 and same - diff > (same0 - diff0) + 0.3, (same0, diff0, same, diff)


def test_queue_waits_for_its_start_step_and_target_sharpness_is_reported():
    cfg = AlignmentConfig(num_prototypes=6, queue_length=6, queue_start_step=2, freeze_prototypes_steps=0)
    sa = StateAlignment(4, cfg).train()
    a, b = _unit(3, 4, 11), _unit(3, 4, 12)
    sa(a, b)
    sa(a, b)
    assert int(sa.queue_filled) == 0 and float(sa.queue.abs().sum()) == 0.0  # no zeros fed to Sinkhorn later
    _, info = sa(a, b)
    assert int(sa.queue_filled) == 3 and 1 / 6 <= float(info["sa_target_max"]) <= 1.0
