"""The common trainer: learning, exact resume, checkpoints, atomic saves, DDP equivalence."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.errors import ConfigError, GevrmError
from gevrm_cli.train.config import TrainConfig
from gevrm_cli.train.trainer import lr_lambda, train

from ._ddp_worker import mse, toy_data


class Noisy(torch.nn.Module):
    """A model whose loss draws global random numbers, so resume must restore the RNG too."""

    def __init__(self) -> None:
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x + 0.1 * torch.randn_like(x))


def _cfg(tmp: Path, **kw) -> TrainConfig:
    base = dict(
        steps=8, batch_size=3, lr=0.02, eps=1e-8, warmup_steps=2, ema_decay=0.9, device="cpu", out=str(tmp),
        seed=3,
    )  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)


def test_loss_goes_down_on_toy_regression(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    res = train(
        model,
        mse,
        toy_data(64),
        TrainConfig(
            steps=150,
            batch_size=16,
            lr=0.05,
            eps=1e-8,
            warmup_steps=0,
            ema_decay=None,
            device="cpu",
            out=str(tmp_path),
        ),
    )
    assert res.final_loss < res.first_loss / 20
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 150 and "samples_per_s" in rows[-1] and "lr" in rows[-1]
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0].startswith("step,loss")
    assert (tmp_path / "run.json").is_file()


def test_resume_is_bit_for_bit(tmp_path: Path) -> None:
    data = toy_data(10)  # 3 batches per epoch: the interruption lands mid-epoch, the run spans epochs
    torch.manual_seed(0)
    full = Noisy()
    train(full, mse, data, _cfg(tmp_path / "full", ckpt_every=100, schedule="cosine"))

    torch.manual_seed(0)
    part = Noisy()
    train(part, mse, data, _cfg(tmp_path / "part", stop_after=4, ckpt_every=100, schedule="cosine"))
    torch.manual_seed(123)  # a fresh process: different global RNG, fresh weights
    resumed = Noisy()
    res = train(resumed, mse, data, _cfg(tmp_path / "part", resume=True, ckpt_every=100, schedule="cosine"))
    assert res.start_step == 4 and res.steps == 8
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), k
    ema_full = load_file(str(tmp_path / "full/checkpoints/last/ema.safetensors"))
    ema_res = load_file(str(tmp_path / "part/checkpoints/last/ema.safetensors"))
    assert all(torch.equal(ema_full[k], ema_res[k]) for k in ema_full)
    steps = [json.loads(x)["step"] for x in (tmp_path / "part/metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 8


def test_checkpoint_layout_and_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    train(
        model, mse, toy_data(), _cfg(tmp_path, steps=6, ckpt_every=2, keep_last=2), config={"model": {"w": 3}}
    )
    root = tmp_path / "checkpoints"
    assert ckpt.list_checkpoints(root) == [4, 6]
    last = root / "last"
    assert last.resolve().name == "00000006"
    assert {p.name for p in last.iterdir()} == {
        "model.safetensors",
        "ema.safetensors",
        "config.json",
        "train_state.pt",
    }
    state, config = ckpt.load_weights(tmp_path, ema=False)
    assert config["model"] == {"w": 3} and config["step"] == 6 and config["train"]["steps"] == 6
    for k, v in model.state_dict().items():
        assert torch.equal(state[k], v)
    ema_state, _ = ckpt.load_weights(tmp_path)
    assert not torch.equal(ema_state["weight"], state["weight"])
    ts = ckpt.load_train_state(last)
    assert ts["step"] == 6 and "optimizer" in ts and len(ts["rng"]) == 1


def test_ddp_prefix_is_stripped(tmp_path: Path) -> None:
    model = torch.nn.Linear(2, 2)
    sd = {"module._orig_mod." + k: v for k, v in model.state_dict().items()}
    ckpt.save_checkpoint(tmp_path, 1, sd, {"a": 1})
    state, _ = ckpt.load_weights(tmp_path / "last")
    assert set(state) == {"weight", "bias"}


def test_crash_mid_save_keeps_previous_last(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = torch.nn.Linear(2, 2)
    ckpt.save_checkpoint(tmp_path, 1, model.state_dict(), {"a": 1}, {"step": 1})
    before = load_file(str(tmp_path / "last" / "model.safetensors"))

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.torch, "save", boom)  # fails after the weights were written
    with torch.no_grad():
        model.weight.add_(1.0)
    with pytest.raises(OSError):
        ckpt.save_checkpoint(tmp_path, 2, model.state_dict(), {"a": 1}, {"step": 2})
    assert ckpt.list_checkpoints(tmp_path) == [1]
    assert not list(tmp_path.glob(".tmp-*"))
    after = load_file(str(tmp_path / "last" / "model.safetensors"))
    assert torch.equal(before["weight"], after["weight"])
    assert ckpt.read_checkpoint_config(tmp_path / "last")["step"] == 1


def test_refuses_empty_data_and_existing_output(tmp_path: Path) -> None:
    empty = torch.utils.data.TensorDataset(torch.zeros(0, 3), torch.zeros(0, 1))
    with pytest.raises(GevrmError, match="no samples"):
        train(torch.nn.Linear(3, 1), mse, empty, _cfg(tmp_path))
    train(torch.nn.Linear(3, 1), mse, toy_data(), _cfg(tmp_path, steps=1))
    with pytest.raises(ConfigError, match="--resume"):
        train(torch.nn.Linear(3, 1), mse, toy_data(), _cfg(tmp_path, steps=1))
    with pytest.raises(ConfigError, match="fsdp"):
        train(torch.nn.Linear(3, 1), mse, toy_data(), _cfg(tmp_path / "f", sharding="fsdp"))
    with pytest.raises(ConfigError, match="ema_decay"):
        TrainConfig(ema_decay=1.5)


def test_defaults_are_the_documented_gevrm_values() -> None:
    from gevrm_cli.train.planner import PlannerTrainConfig
    from gevrm_cli.train.policy import PolicyTrainConfig

    t = TrainConfig()  # module docstring: Open-Sora v1.2 / GEVRM planner
    assert (t.lr, t.eps, t.warmup_steps, t.ema_decay, t.batch_size, t.grad_clip) == (
        1e-4,
        1e-15,
        1000,
        0.99,
        6,
        1.0,
    )
    assert (t.weight_decay, t.betas, t.schedule) == (0.0, (0.9, 0.999), "constant")
    p = PlannerTrainConfig().train
    assert (p.lr, p.eps, p.warmup_steps, p.ema_decay, p.batch_size, p.grad_clip) == (
        1e-4,
        1e-15,
        1000,
        0.99,
        6,
        1.0,
    )
    q = PolicyTrainConfig().train  # jaxrl_m gc_ddpm_bc
    assert (q.lr, q.eps, q.warmup_steps, q.ema_decay, q.batch_size, q.grad_clip) == (
        3e-4,
        1e-8,
        2000,
        0.998,
        256,
        None,
    )
    assert q.schedule == "cosine"


def test_schedule_warmup_then_cosine() -> None:
    f = lr_lambda(TrainConfig(steps=10, lr=1.0, warmup_steps=4, schedule="cosine", min_lr=0.1))
    assert f(0) == pytest.approx(0.2) and f(3) == pytest.approx(0.8)
    assert f(4) == pytest.approx(1.0) and f(10) == pytest.approx(0.1)
    assert lr_lambda(TrainConfig(steps=10, warmup_steps=0))(7) == 1.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_matches_doubled_batch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import multiprocessing as mp

    from . import _ddp_worker

    port = _free_port()
    # rank 1 in a spawned process, rank 0 here (one interpreter start less)
    child = mp.get_context("spawn").Process(
        target=_ddp_worker.run, args=(1, 2, port, str(tmp_path / "ddp"), 4)
    )
    child.start()
    with monkeypatch.context() as m:
        for k, v in _ddp_worker.torchrun_env(0, 2, port).items():
            m.setenv(k, v)
        _ddp_worker.run(0, 2, port, str(tmp_path / "ddp"), 4, set_env=False)
    child.join(timeout=120)
    assert child.exitcode == 0
    with monkeypatch.context() as m:
        for k, v in _ddp_worker.torchrun_env(0, 1, _free_port()).items():
            m.setenv(k, v)
        _ddp_worker.run(0, 1, 0, str(tmp_path / "one"), 8, set_env=False)
    a, _ = ckpt.load_weights(tmp_path / "ddp", ema=False)
    b, _ = ckpt.load_weights(tmp_path / "one", ema=False)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)
    torch.manual_seed(0)  # the update really moved the weights
    start = torch.nn.Linear(3, 1)
    assert not torch.allclose(start.weight, a["weight"])


def test_two_process_sa_targets_equal_single_process_on_the_concatenated_batch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import multiprocessing as mp

    from safetensors.torch import load_file

    from . import _ddp_worker

    port = _free_port()
    child = mp.get_context("spawn").Process(target=_ddp_worker.run_sa, args=(1, 2, port, str(tmp_path)))
    child.start()
    with monkeypatch.context() as m:
        for k, v in _ddp_worker.torchrun_env(0, 2, port).items():
            m.setenv(k, v)
        _ddp_worker.run_sa(0, 2, port, str(tmp_path), set_env=False)
    child.join(timeout=120)
    assert child.exitcode == 0
    ranks = [load_file(tmp_path / f"rank{r}.safetensors") for r in (0, 1)]
    single = _ddp_worker.sa_forwards(0, 1)  # one process, the whole batch of 8
    local = _ddp_worker.sa_forwards(0, 2, gather=False)  # rank 0's rows alone: what per-rank Sinkhorn gave
    for key, q in single.items():  # step 0: the batch; step 1: queue of both ranks' rows + the batch
        assert q.shape[0] == 8
        torch.testing.assert_close(torch.cat([ranks[0][key], ranks[1][key]]), q, rtol=1e-5, atol=1e-7)
        assert not torch.allclose(local[key], q[:4], atol=1e-4), key


def test_trainer_driven_by_hand_equals_train(tmp_path: Path) -> None:
    from gevrm_cli.train.trainer import Trainer

    data = toy_data(10)
    torch.manual_seed(0)
    ref = Noisy()
    train(ref, mse, data, _cfg(tmp_path / "ref", steps=5, ckpt_every=100))

    torch.manual_seed(0)
    model = Noisy()
    trainer = Trainer(model, mse, data, _cfg(tmp_path / "hand", steps=5, ckpt_every=100))
    trainer.model.train()
    losses = []
    for _ in range(5):
        stats = trainer.step()
        trainer.log(stats)
        losses.append(stats.loss)
    trainer.checkpoint()
    assert trainer.step_num == 5 and stats.lr > 0 and stats.grad_norm is not None
    assert trainer.history[0]["loss"] == losses[0]  # the first step always gets a row
    for (k, a), b in zip(ref.state_dict().items(), model.state_dict().values()):
        assert torch.equal(a, b), k
    # restore() puts a fresh trainer where the checkpoint left off
    again = Trainer(Noisy(), mse, data, _cfg(tmp_path / "hand", steps=6, ckpt_every=100, resume=True))
    assert again.start_step == again.step_num == 5 and again.fit().steps == 6


class _BlowsUp(torch.nn.Module):
    """A regression model whose loss jumps 10^5-fold from step ``at`` on, as the 4x-downsampling VAE's did."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.lin, self.at, self.calls = torch.nn.Linear(3, 1), at, 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.lin(x) * (1e3 if self.calls >= self.at else 1.0)


def test_divergence_stops_before_saving_the_blown_up_weights(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, steps=40, log_every=5, ckpt_every=10, keep_last=5, lr=0.01)
    with pytest.raises(
        GevrmError, match=r"diverged at step 25: .*1000x the lowest.*above the first.*00000020"
    ):
        train(_BlowsUp(at=24), mse, toy_data(), cfg)
    assert ckpt.list_checkpoints(tmp_path / "checkpoints") == [10, 20]
    assert ckpt.read_checkpoint_config(tmp_path / "checkpoints" / "last")["step"] == 20
    # a blow-up between two metrics rows is caught by the checkpoint it would have saved
    cfg = _cfg(tmp_path / "ck", steps=40, log_every=7, ckpt_every=10, keep_last=5, lr=0.01)
    with pytest.raises(GevrmError, match="diverged at step 30"):
        train(_BlowsUp(at=29), mse, toy_data(), cfg)
    assert ckpt.list_checkpoints(tmp_path / "ck" / "checkpoints") == [10, 20]
    # the same run with the check off trains on through the blow-up
    res = train(_BlowsUp(at=24), mse, toy_data(), _cfg(tmp_path / "off", steps=40, divergence_factor=None))
    assert res.steps == 40 and res.final_loss > 1e4
    with pytest.raises(ConfigError, match="divergence_factor"):
        TrainConfig(divergence_factor=1.0)
