"""Goal-guided policy inference time per control step, in the format of the GEVRM paper's Table 7.

    python bench/bench_policy.py [--size 200] [--steps 48] [--device cpu|cuda] [--threads 1] [--preset paper|small]

Rows: the diffusion policy (DP, 20 DDPM steps) executing 1, 2, 3 or 4 actions of each predicted chunk
open loop, and the deterministic MLP head. "Infer. time" is wall time of ``GevrmPolicy.step`` averaged
over ``--steps`` control steps (goals fixed: the planner's cost is excluded, as in Table 7), and the
ratio is against DP with 1 open-loop step, measured in the same run. The paper's numbers (GPU):
DP 1/2/3/4: 0.077 / 0.044 / 0.027 / 0.020 s, MLP 0.019 s. Weights are random (timing only).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from gevrm_cli.models.alignment import AlignmentConfig
from gevrm_cli.models.resnet import ResNetConfig
from gevrm_cli.policies.gevrm.agent import GevrmPolicy, PlannerGoals
from gevrm_cli.policies.gevrm.configuration import GevrmPolicyConfig, PolicyModelConfig, ScoreNetConfig
from gevrm_cli.policies.gevrm.factory import build_policy_model


class StillPlanner:
    """Returns the condition frame repeated: goal generation costs nothing here."""

    def generate(self, cond_frames, instructions, num_frames, steps=None, cfg_scale=None, generator=None):
        c = torch.as_tensor(np.asarray(cond_frames))
        return c[:, -1:].repeat(1, num_frames, 1, 1, 1)


def model_config(kind: str, preset: str, size: int) -> PolicyModelConfig:
    if preset == "paper":
        return PolicyModelConfig(
            kind=kind, image_size=size
        )  # ResNet-34 x 2, 3000 prototypes, MLP-ResNet 3 x 256
    return PolicyModelConfig(
        kind=kind,
        image_size=size,
        encoder=ResNetConfig(depths=(1, 1), base_width=16),
        alignment=AlignmentConfig(num_prototypes=64),
        score=ScoreNetConfig(hidden_dim=128, num_blocks=2),
    )


def time_policy(kind: str, chunk: int, args: argparse.Namespace) -> float:
    torch.manual_seed(0)
    model = build_policy_model(model_config(kind, args.preset, args.size))
    # One plan for the whole run (the policy's inference is timed), whose last frame is every goal:
    # with goal_select="next" a 2-frame plan could not cover the re-plan interval.
    cfg = GevrmPolicyConfig(
        replan_every=10**9,
        action_chunk=chunk,
        device=args.device,
        condition_frames=1,
        goal_frames=2,
        goal_select="final",
    )
    pol = GevrmPolicy(model, cfg, PlannerGoals(StillPlanner(), cfg))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (args.size, args.size, 3), dtype=np.uint8) for _ in range(8)]
    obs = [{"rgb_obs": {"rgb_static": f}} for f in frames]
    for i in range(4):  # warm-up (and the one plan)
        pol.step(obs[i % 8], "open the drawer")
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    sync()
    t0 = time.perf_counter()
    for i in range(args.steps):
        pol.step(obs[i % 8], "open the drawer")
    sync()
    return (time.perf_counter() - t0) / args.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=200, help="static camera resolution (CALVIN 200)")
    ap.add_argument("--steps", type=int, default=48, help="timed control steps per row (a multiple of 12)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--threads", type=int, default=1, help="torch CPU threads (1: least noise on shared cores)"
    )
    ap.add_argument("--repeats", type=int, default=3, help="median of this many timings per row")
    ap.add_argument("--preset", choices=("paper", "small"), default="paper")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with torch.inference_mode():

        def med(kind: str, chunk: int) -> float:
            return float(np.median([time_policy(kind, chunk, args) for _ in range(args.repeats)]))

        rows = [("DP", c, med("diffusion", c)) for c in (1, 2, 3, 4)]
        rows.append(("MLP", None, med("mlp", 1)))
    base = rows[0][2]
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU, {args.threads} threads"
    print(f"# preset={args.preset} size={args.size} device={dev} steps={args.steps}")
    print(f"{'Algo.':<6}{'Control steps':>14}{'Infer. time [s]':>17}{'vs DP-1':>9}{'Hz':>8}")
    for name, chunk, t in rows:
        print(f"{name:<6}{chunk if chunk else '-':>14}{t:>17.4f}{t / base:>9.2f}{1 / t:>8.1f}")


if __name__ == "__main__":
    main()
