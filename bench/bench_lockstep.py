"""Batched inference across environments: policy steps/s and chains/hour for --envs-per-worker K = 1, 4, 16.

A small goal-guided diffusion GEVRM (untrained, 64 px, 20 denoising steps, a planner stand-in that
returns the observation as the goal) on the builtin env with a small static camera, a short step
budget so every chain costs the same; K = 1 is the unbatched evaluation and the baseline of the
ratios. The results of every K are checked against K = 1 (they must be identical).

    python bench/bench_lockstep.py --chains 16 --ep-len 20
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gevrm_cli.evaluation.runner import EvalConfig, run_eval


class EchoPlanner:
    """Goals = copies of the last condition frame (no planner network: the policy forward is timed)."""

    def generate(self, cond_frames, instructions, num_frames, steps=None, cfg_scale=None, generator=None):
        last = torch.as_tensor(np.asarray(cond_frames))[:, -1:]
        return last.repeat(1, num_frames, 1, 1, 1)


def small_gevrm():
    """The policy the benchmark evaluates (``--policy bench_lockstep:small_gevrm``)."""
    from gevrm_cli.models.alignment import AlignmentConfig
    from gevrm_cli.models.resnet import ResNetConfig
    from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
    from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig
    from gevrm_cli.policies.gevrm.modeling import DiffusionPolicy

    torch.manual_seed(0)
    model = DiffusionPolicy(
        PolicyModelConfig(
            encoder=ResNetConfig(depths=(1, 1), base_width=16),
            alignment=AlignmentConfig(num_prototypes=8),
            image_size=64,
        )
    )
    cfg = GevrmPolicyConfig(replan_every=20, condition_frames=2, goal_frames=22, action_chunk=1)
    return GevrmPolicy(model, cfg, PlannerGoals(EchoPlanner(), cfg))


def measure(k: int, chains: int, ep_len: int, root: Path) -> tuple[float, int, dict]:
    cfg = EvalConfig(
        policy="bench_lockstep:small_gevrm", chains=chains, ep_len=ep_len, static_size=64,
        gripper_size=0, envs_per_worker=k, out=root / f"k{k}",
    )  # fmt: skip
    t0 = time.perf_counter()
    result = run_eval(cfg)
    dt = time.perf_counter() - t0
    recs = [json.loads(x) for x in (root / f"k{k}" / "chains.jsonl").read_text().splitlines()]
    steps = sum(sum(r["steps"]) for r in recs)
    return dt, steps, result.report["arms"]


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))  # so --policy bench_lockstep:small_gevrm imports
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=16)
    ap.add_argument("--ep-len", type=int, default=20)
    ap.add_argument("--ks", default="1,4,16")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ks = [int(k) for k in args.ks.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_eval(EvalConfig(policy="bench_lockstep:small_gevrm", chains=1, ep_len=2, out=root / "warm"))
        runs = {k: measure(k, args.chains, args.ep_len, root) for k in ks}
    base_dt, base_steps, base_arms = runs[ks[0]]
    print(
        f"chains={args.chains} ep_len={args.ep_len}, small diffusion GEVRM (64 px), builtin env, 1 torch thread"
    )
    for k, (dt, steps, arms) in runs.items():
        print(
            f"K={k:>2}: {steps / dt:7.1f} policy steps/s ({steps / dt / (base_steps / base_dt):5.2f}x)   "
            f"{3600 * args.chains / dt:8.1f} chains/h ({base_dt / dt:5.2f}x)   identical results: {arms == base_arms}"
        )


if __name__ == "__main__":
    main()
