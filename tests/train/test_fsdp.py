"""train.sharding=fsdp (torch's fully_shard) with 2 gloo processes on the tiny STDiT planner: per-block
units, shard-local EMA, save/resume, and resume across DDP <-> FSDP through the full state dict."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.errors import ConfigError


def _fsdp_unsupported() -> str | None:
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_gloo_available():
        return "torch.distributed with gloo is not available in this torch build"
    try:
        from torch.distributed.fsdp import fully_shard  # noqa: F401
    except ImportError as e:
        return f"torch {torch.__version__} has no torch.distributed.fsdp.fully_shard ({e})"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def fsdp_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every run of _fsdp_worker.RUNS on 2 processes (rank 1 spawned, rank 0 here)."""
    import multiprocessing as mp

    reason = _fsdp_unsupported()
    if reason:
        pytest.skip(reason)
    from . import _fsdp_worker

    root = tmp_path_factory.mktemp("fsdp")
    port = _free_port()
    child = mp.get_context("spawn").Process(target=_fsdp_worker.run, args=(1, 2, port, str(root)))
    child.start()
    with pytest.MonkeyPatch.context() as m:
        for k, v in _fsdp_worker.torchrun_env(0, 2, port).items():
            m.setenv(k, v)
        _fsdp_worker.run(0, 2, port, str(root), set_env=False)
    child.join(timeout=120)
    assert child.exitcode == 0
    return root


def _weights(run: Path, ema: bool) -> dict[str, torch.Tensor]:
    return ckpt.load_weights(run, ema=ema)[0]


def test_fsdp_shards_per_block_and_leaves_the_vae_whole() -> None:
    from gevrm_cli.models.planner import PlannerConfig
    from gevrm_cli.train.planner import TrainablePlanner

    planner = TrainablePlanner(PlannerConfig.tiny())
    units = planner.fsdp_units()
    assert len(units) == 2 * planner.cfg.stdit.depth + 1 and units[-1] is planner.stdit
    assert all(not any(u is m for m in planner.vae.modules()) for u in units)


def test_fsdp_trains_saves_and_resumes_like_ddp(fsdp_runs: Path) -> None:
    ref, ref_ema = _weights(fsdp_runs / "ddp", False), _weights(fsdp_runs / "ddp", True)
    got, got_ema = _weights(fsdp_runs / "fsdp", False), _weights(fsdp_runs / "fsdp", True)
    assert got.keys() == ref.keys()  # full state dict, no wrapper prefixes, VAE included
    for k in ref:  # reduce-scatter vs all-reduce and a sharded grad norm: float rounding only
        torch.testing.assert_close(got[k], ref[k], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got_ema[k], ref_ema[k], rtol=1e-4, atol=1e-4)
    first = ckpt.load_weights(fsdp_runs / "fsdp" / "checkpoints" / "00000002", ema=False)[0]
    k = "stdit.final_layer.linear.weight"
    assert not torch.allclose(first[k], got[k])  # the resumed half trained
    state = ckpt.load_train_state(fsdp_runs / "fsdp")
    assert state["step"] == 4 and all(isinstance(n, str) for n in state["optimizer"]["state"])


@pytest.mark.parametrize("run", ["ddp_to_fsdp", "fsdp_to_ddp"])
def test_resume_converts_between_ddp_and_fsdp(fsdp_runs: Path, run: str) -> None:
    ref, ref_ema = _weights(fsdp_runs / "ddp", False), _weights(fsdp_runs / "ddp", True)
    got, got_ema = _weights(fsdp_runs / run, False), _weights(fsdp_runs / run, True)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(got_ema[k], ref_ema[k], rtol=1e-4, atol=1e-4)
    ids = [type(n) for n in ckpt.load_train_state(fsdp_runs / run)["optimizer"]["state"]]
    assert set(ids) == ({str} if run == "ddp_to_fsdp" else {int})  # saved in the resuming mode's form


def test_optimizer_state_of_other_parameters_is_refused() -> None:
    from gevrm_cli.train.trainer import _optim_ids_to_names, _optim_names_to_ids

    by_name = {"state": {"a": {}}, "param_groups": [{"lr": 1.0, "params": ["a"]}]}
    with pytest.raises(ConfigError, match="fsdp.*ddp run"):
        _optim_names_to_ids(by_name, ["a", "b"])
    by_id = {"state": {0: {}}, "param_groups": [{"lr": 1.0, "params": [0]}]}
    with pytest.raises(ConfigError, match="ddp.*fsdp run"):
        _optim_ids_to_names(by_id, ["a", "b"])
    assert _optim_names_to_ids(_optim_ids_to_names(by_id, ["a"]), ["a"]) == by_id
