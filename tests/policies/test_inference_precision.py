"""bf16 autocast inference (the paper's Table 6 runs bf16): planner generation and policy sampling under
bf16 equal fp32 within a stated tolerance on CPU; the agent YAML's ``precision`` reaches both networks;
TF32 is switched on for CUDA devices only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from policy_helpers import tiny_config

from gevrm_cli.checkpoint import save_checkpoint
from gevrm_cli.config import to_dict
from gevrm_cli.errors import ConfigError
from gevrm_cli.models.planner import Planner, PlannerConfig
from gevrm_cli.policies.gevrm.configuration import ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import load_agent, load_planner
from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy
from gevrm_cli.utils import enable_tf32, inference_dtype

# The tolerances, with >= 2x margin over what 3-8 seeds of these untrained tiny networks measured:
# planner plans mean 1.2-1.4 levels, 99th percentile 6-8; policy head input and ε̂ 0.3-1.2 % relative;
# whole chunks with x0 clipping mean <= 0.0065, max <= 0.125. (With jaxrl_m's default clipping of the
# sample, an untrained ε̂ divided by √(1 - ᾱ) at the first step flips single dimensions across ±2 in
# both precisions alike, which says nothing of bf16: the chunk test uses clip_target x0.)
PLANNER_MEAN_LEVELS, PLANNER_P99_LEVELS = 3.0, 16.0  # of 255, over every pixel of 10-step plans
POLICY_NET_REL = 3e-2  # ‖Δ‖ / ‖fp32‖ of the head input and of ε̂
POLICY_MEAN_ABS, POLICY_MAX_ABS = 0.02, 0.25  # sampled chunks, whose range is ±2 (clip_sample)


def test_planner_generation_under_bf16_autocast_equals_fp32_within_tolerance() -> None:
    torch.manual_seed(0)
    planner = Planner(PlannerConfig.tiny()).eval()
    obs = np.random.default_rng(0).integers(0, 256, (2, 5, 32, 32, 3), dtype=np.uint8)
    plans = []
    for dtype in (None, torch.bfloat16):
        planner.inference_dtype = dtype
        g = torch.Generator().manual_seed(0)
        clip = planner.generate(
            obs, ["open the drawer", "lift the red block"], 9, steps=10, cfg_scale=3.0, generator=g
        )
        plans.append(clip.float())
    diff = (plans[0] - plans[1]).abs()
    assert diff.max() > 0  # bf16 did run
    assert diff.mean() <= PLANNER_MEAN_LEVELS and torch.quantile(diff.flatten(), 0.99) <= PLANNER_P99_LEVELS


def test_policy_sampling_under_bf16_autocast_equals_fp32_within_tolerance() -> None:
    torch.manual_seed(0)
    score = ScoreNetConfig(hidden_dim=128, num_blocks=2, dropout=0.0, clip_target="x0")
    model = DiffusionPolicy(tiny_config(score=score)).eval()
    g = torch.Generator().manual_seed(1)
    obs, goal = torch.rand(8, 3, 16, 16, generator=g), torch.rand(8, 3, 16, 16, generator=g)
    x, k = torch.randn(8, 2, 7, generator=g), torch.full((8,), 10)
    fp32 = model.sample(obs, goal, generator=torch.Generator().manual_seed(0))
    cond32, _, _ = model.condition(obs, goal, None)
    eps32 = model.score(cond32, x, k)
    model.inference_dtype = torch.bfloat16
    bf16 = model.sample(obs, goal, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        cond16, _, _ = model.condition(obs, goal, None)
        eps16 = model.score(cond32, x, k)
    assert bf16.dtype == torch.float32 and not torch.equal(fp32, bf16)  # bf16 did run
    for lo, hi in ((cond16, cond32), (eps16, eps32)):
        assert (lo.float() - hi).norm() / hi.norm() <= POLICY_NET_REL
    diff = (fp32 - bf16).abs()
    assert diff.mean() <= POLICY_MEAN_ABS and diff.max() <= POLICY_MAX_ABS


def test_precision_reaches_planner_and_policy_from_the_agent_yaml(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(tiny_config(image_size=32))
    policy_dir = save_checkpoint(
        tmp_path / "policy", 1, model.state_dict(), {"kind": "policy", "model": to_dict(model.config)}
    )
    stored = {"kind": "planner", "planner": to_dict(PlannerConfig.tiny()), "clips": {"size": 32}}
    planner_dir = save_checkpoint(tmp_path / "planner", 1, Planner(PlannerConfig.tiny()).state_dict(), stored)
    assert load_planner(planner_dir).inference_dtype is None  # fp32 unless asked
    assert load_planner(planner_dir, precision="auto").inference_dtype is None  # auto: fp32 on a CPU
    yaml = tmp_path / "gevrm.yaml"
    yaml.write_text(
        f"checkpoint: {policy_dir}\nplanner: {planner_dir}\n"
        "goal_frames: 17\nreplan_every: 4\nplanner_steps: 1\nprecision: bf16\n"
    )
    agent = load_agent(str(yaml))
    assert agent.model.inference_dtype is torch.bfloat16 and agent.planner.inference_dtype is torch.bfloat16
    assert agent.describe()["precision"] == "bf16"
    frames = agent.goals.plan(
        [np.zeros((32, 32, 3), np.uint8)] * 5, "open the drawer", torch.Generator().manual_seed(0)
    )
    assert frames.shape[1:] == (32, 32, 3)


def test_inference_dtype_and_tf32_follow_the_device() -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    assert inference_dtype("auto", cpu) is None and inference_dtype("auto", cuda) is torch.bfloat16
    assert inference_dtype("bf16", cpu) is torch.bfloat16 and inference_dtype("fp32", cuda) is None
    with pytest.raises(ConfigError, match="precision='fp16': must be auto, fp32 or bf16"):
        inference_dtype("fp16", cpu)
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
        enable_tf32(cpu)
        assert not torch.backends.cuda.matmul.allow_tf32
        enable_tf32(cuda)  # only flags: no GPU is touched
        assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before
