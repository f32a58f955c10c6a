"""`gevrm train planner|policy --dry-run`: the activation estimate against the CPU allocator's measured
peak of scaled-down runs, and the report through the CLI."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors.torch import load_file
from torch.profiler import ProfilerActivity, profile

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.cli.app import run as cli
from gevrm_cli.models.stdit import STDiT3, STDiTConfig
from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model
from gevrm_cli.train.activations import policy_activations, stdit_activations
from gevrm_cli.train.dry_run import count_params, t5_params

TOLERANCE = 0.25  # the bound on estimate vs measured


def measured(fn: Callable[[], Any]) -> tuple[int, int]:
    """(peak, end) bytes the CPU allocator holds above its level at the start of ``fn()``: the
    profiler's memory events (allocations +, frees −) in time order, summed."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = [e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"]
    live = peak = 0
    for e in sorted(events, key=lambda e: e.start_ns()):
        live += e.nbytes()
        peak = max(peak, live)
    return peak, live


def close(estimate: int, real: int) -> bool:
    return abs(estimate - real) <= TOLERANCE * real


TINY = STDiTConfig(depth=2, hidden_size=64, num_heads=4, caption_channels=32, model_max_length=16)
B, LATENT, L = 2, (4, 5, 16, 16), 16  # 5 latents of 16x16 -> 8x8 = 64 tokens per frame


def _stdit_step(model: STDiT3, precision: str, forward_only: bool = False) -> Callable[[], Any]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(B, *LATENT, generator=g)
    y = torch.randn(B, L, TINY.caption_channels, generator=g)
    y_mask = torch.ones(B, L, dtype=torch.bool)
    x_mask = torch.ones(B, LATENT[1], dtype=torch.bool)
    x_mask[:, :2] = False
    held: list[torch.Tensor] = []

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            out = model(x, torch.full((B,), 500.0), y, y_mask, torch.full((B,), 30.0), x_mask=x_mask)
            loss = out[:, :4].float().square().mean()
        if forward_only:
            held.append(loss)  # keeps the graph (the activations) alive past the measurement
        else:
            loss.backward()

    return step


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_stdit_activation_estimate_matches_measured(precision: str) -> None:
    est = stdit_activations(TINY, B, LATENT, L, condition_latents=2, precision=precision)
    torch.manual_seed(0)
    model = STDiT3(dataclasses.replace(TINY)).train()
    grads = 4 * count_params(model).trainable

    _, kept = measured(_stdit_step(model, precision, forward_only=True))
    assert close(est.saved, kept), (est.saved, kept)  # what the forward leaves for the backward

    peak, _ = measured(_stdit_step(model, precision))
    assert close(est.saved + grads, peak), (est.saved + grads, peak)

    model.zero_grad(set_to_none=True)
    model.cfg.grad_checkpoint = True
    peak_ckpt, _ = measured(_stdit_step(model, precision))
    assert est.checkpointed is not None and est.checkpointed < est.saved / 2
    assert close(est.checkpointed + grads, peak_ckpt), (est.checkpointed + grads, peak_ckpt)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_policy_activation_estimate_matches_measured(precision: str) -> None:
    cfg = PolicyModelConfig(image_size=32)
    cfg = dataclasses.replace(
        cfg, encoder=dataclasses.replace(cfg.encoder, depths=[1, 1, 1, 1], base_width=8)
    )
    est = policy_activations(cfg, batch=4, precision=precision)
    torch.manual_seed(0)
    model = build_policy_model(cfg).train()
    obs, goal = torch.rand(4, 3, 32, 32), torch.rand(4, 3, 32, 32)
    actions = torch.rand(4, cfg.horizon, cfg.action_dim)
    held: list[Any] = []

    def forward() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            held.append(model(obs, goal, actions))  # keeps the graph alive past the measurement

    _, kept = measured(forward)
    assert close(est.saved, kept), (est.saved, kept)
    assert est.checkpointed is None  # no checkpoint units in the policy


def test_t5_xxl_size() -> None:
    n, _ = t5_params(None)
    assert 4.7e9 < n < 4.8e9  # T5-v1.1-XXL's encoder: 4.76 B parameters


def test_dry_run_cli(capsys: pytest.CaptureFixture[str]) -> None:
    base = ["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", "--dry-run"]
    assert cli([*base, "--gpus", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["stage"] == "planner" and report["batch"]["global"] == 2 * report["batch"]["per_process"]
    ddp, fsdp = report["per_gpu"]["ddp"], report["per_gpu"]["fsdp"]
    assert fsdp["adam"] * 2 == ddp["adam"] and ddp["total"] == sum(v for k, v in ddp.items() if k != "total")
    ckpt = report["checkpoint"]
    assert (
        ckpt["per_checkpoint"] == ckpt["model.safetensors"] + ckpt["ema.safetensors"] + ckpt["train_state.pt"]
    )
    assert report["activations"]["with_checkpointing"] < report["activations"]["without_checkpointing"]

    assert cli([*base]) == 0
    text = capsys.readouterr().out
    assert "per GPU, FSDP" in text and "activations" in text

    policy = ["train", "policy", "--recipe", "recipes/minicalvin/policy.yaml", "--dry-run", "--json"]
    assert cli(policy) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["stage"] == "policy" and report["activations"]["with_checkpointing"] is None

    assert cli(["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml"]) == 2
    assert "--data" in capsys.readouterr().err
    assert cli([*base, "--gpus", "0"]) == 2


@pytest.mark.parametrize(
    "extra",
    [["--vae", "runs/vae"], ["--init", "runs/x"], ["--data", "x.h5"], ["--steps", "5"], ["--resume"]],
)
def test_dry_run_refuses_options_it_would_ignore(
    extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", "--dry-run"]
    assert cli([*base, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and extra[0] in err and "reads only the recipe" in err


def test_gpus_without_dry_run_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "policy", "--recipe", "recipes/minicalvin/policy.yaml", "--data", "x.h5", "--gpus", "8"]
    assert cli(argv) == 2
    assert "--gpus" in capsys.readouterr().err


def test_checkpoint_sizes_match_dry_run_and_ema_skips_frozen(tiny_h5: Path, tmp_path: Path, capsys) -> None:
    """A planner checkpoint's files are the sizes --dry-run states; ema.safetensors holds only the
    EMA-tracked (trainable) tensors, and load_weights(ema=True) lays them over model.safetensors."""
    small = ["--set", "clips.frames=5", "--set", "clips.size=32", "--set", "train.batch_size=2"]
    small += ["--set", "planner.masks.condition_latents=[1]"]
    base = ["train", "planner", "--recipe", "recipes/minicalvin/planner.yaml", *small]
    assert cli([*base, "--dry-run", "--json"]) == 0
    est = json.loads(capsys.readouterr().out)["checkpoint"]
    out = tmp_path / "planner"
    assert (
        cli([*base, "--data", str(tiny_h5), "--out", str(out), "--device", "cpu", "--steps", "1", "--json"])
        == 0
    )
    capsys.readouterr()
    last = out / "checkpoints" / "last"
    for name in ("model.safetensors", "ema.safetensors"):  # + a JSON header of a few KiB
        assert 0 <= (last / name).stat().st_size - est[name] < 64 * 1024, name
    assert (
        abs((last / "train_state.pt").stat().st_size - est["train_state.pt"])
        < 0.1 * est["train_state.pt"] + 2**17
    )

    ema = load_file(str(last / "ema.safetensors"))
    model = load_file(str(last / "model.safetensors"))
    assert ema and not any(k.startswith("vae.") for k in ema) and set(ema) < set(model)
    state, _ = ckpt.load_weights(last, ema=True)
    assert set(state) == set(model)
    assert all(torch.equal(state[k], ema[k]) for k in ema)
    assert all(torch.equal(state[k], model[k]) for k in model if k not in ema)
