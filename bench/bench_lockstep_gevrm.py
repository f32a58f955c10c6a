"""Batched planning across lockstep envs: chains/s of --envs-per-worker K for GEVRM with planner goals
and for the visual policy with oracle goals, ratios vs K = 1 measured in the same run.

Both use the demo's architectures (recipes/minicalvin: the 64 px STDiT/VAE planner, 20 Euler steps
with text CFG, and the 64 px goal-guided diffusion policy, 20 denoising steps) and the demo's
closed-loop settings (``demo.plan.DEMO_AGENT``: re-plan every 20 steps, 5 condition frames, 17-frame
plans), randomly initialised and saved as checkpoints, then run through ``gevrm eval --policy gevrm``
on the builtin env (static camera 64 px, no gripper camera). An untrained policy fails the first
subtask, so every chain costs ``--ep-len`` steps; with planner goals a chain re-plans every 20 steps,
and with K envs the envs due at a step share one planner call and every step one policy forward.
Oracle goals record a scripted-expert rollout per subtask in each env (not batched). Every K's
chains.jsonl and results are checked against K = 1 (tests/evaluation/test_lockstep.py checks actions).

    python bench/bench_lockstep_gevrm.py --chains 16 --ep-len 40 --ks 1,4,8,16
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import yaml

from gevrm_cli.evaluation.runner import EvalConfig, run_eval

RECIPES = Path(__file__).resolve().parents[1] / "recipes" / "minicalvin"


def write_models(root: Path) -> dict[str, Path]:
    """Random demo-sized policy and planner checkpoints and the two agent YAMLs that run them."""
    from gevrm_cli.checkpoint import save_checkpoint
    from gevrm_cli.config import from_dict, to_dict
    from gevrm_cli.demo.plan import DEMO_AGENT
    from gevrm_cli.models.planner import Planner, PlannerConfig
    from gevrm_cli.policies.gevrm.configuration import PolicyModelConfig
    from gevrm_cli.policies.gevrm.factory import build_policy_model

    policy_recipe = yaml.safe_load((RECIPES / "policy.yaml").read_text())
    planner_recipe = yaml.safe_load((RECIPES / "planner.yaml").read_text())
    torch.manual_seed(0)
    model = build_policy_model(from_dict(PolicyModelConfig, policy_recipe["model"], prefix="model."))
    policy = save_checkpoint(
        root / "policy", 1, model.state_dict(), {"kind": "policy", "model": to_dict(model.config)}
    )
    pcfg = from_dict(PlannerConfig, planner_recipe["planner"], prefix="planner.")
    clips = {k: planner_recipe["clips"][k] for k in ("size", "frame_interval", "frames")}
    planner = save_checkpoint(
        root / "planner",
        1,
        Planner(pcfg).state_dict(),
        {"kind": "planner", "planner": to_dict(pcfg), "clips": clips},
    )
    yamls = {}
    for name, goals in (("gevrm-planner", {"goals": "planner"}), ("visual-oracle", {"goals": "oracle"})):
        body = {"checkpoint": str(policy), **DEMO_AGENT, **goals}
        if goals["goals"] == "planner":  # a planner under oracle goals is refused
            body["planner"] = str(planner)
        yamls[name] = root / f"{name}.yaml"
        yamls[name].write_text(yaml.safe_dump(body, sort_keys=False))
    return yamls


def measure(agent: Path, k: int, chains: int, ep_len: int, out: Path) -> tuple[float, float, Any, Any]:
    """(wall s, CPU s of this process, chain records, per-arm results) of one evaluation."""
    cfg = EvalConfig(
        policy="gevrm", checkpoint=str(agent), chains=chains, ep_len=ep_len, static_size=64,
        gripper_size=0, envs_per_worker=k, out=out,
    )  # fmt: skip
    t0, c0 = time.perf_counter(), time.process_time()
    result = run_eval(cfg)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    recs = [json.loads(x) for x in (out / "chains.jsonl").read_text().splitlines()]
    chains_seen = sorted((r["chain"], r["steps"], r["completed"], r["error"]) for r in recs)
    return dt, cpu, chains_seen, result.report["arms"]


def unbatched_planning(agent: Path, k: int, chains: int, ep_len: int, out: Path) -> Any:
    """:func:`measure` with ``PlannerGoals.plan_batch`` hidden: lockstep as before batched planning
    (one planner call per env per re-plan, the policy forward still batched)."""
    from gevrm_cli.policies.gevrm.agent import PlannerGoals

    saved = PlannerGoals.plan_batch
    PlannerGoals.plan_batch = None  # type: ignore[assignment,method-assign]
    try:
        return measure(agent, k, chains, ep_len, out)
    finally:
        PlannerGoals.plan_batch = saved  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=16)
    ap.add_argument("--ep-len", type=int, default=40)
    ap.add_argument("--ks", default="1,4,8,16")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds; the best of each is shown")
    ap.add_argument("--policies", default="gevrm-planner,visual-oracle")
    ap.add_argument(
        "--unbatched-planning-k", type=int, default=8, help="also run this K planning env by env (0: skip)"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)  # what every chain runs on anyway (utils.one_torch_thread)
    ks = [int(k) for k in args.ks.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        yamls = write_models(root)
        for name in args.policies.split(","):
            load = os.getloadavg()[0]
            measure(yamls[name], 1, 1, 2, root / f"warm-{name}")  # imports, first forwards
            settings: list[tuple[str, Any]] = [
                (f"K={k:>2}", lambda k=k, **kw: measure(k=k, **kw)) for k in ks
            ]
            if name == "gevrm-planner" and args.unbatched_planning_k:
                k = args.unbatched_planning_k
                settings.append(
                    (f"K={k:>2}, planning env by env", lambda k=k, **kw: unbatched_planning(k=k, **kw))
                )
            best: dict[str, list[float]] = {}
            same: dict[str, bool] = {}
            reference = None
            for r in range(args.rounds):  # interleaved, so a busy spell of the machine hits every setting
                for label, run in settings:
                    dt, cpu, seen, arms = run(
                        agent=yamls[name],
                        chains=args.chains,
                        ep_len=args.ep_len,
                        out=root / f"{name}-{r}-{label}",
                    )
                    reference = reference or (seen, arms)
                    same[label] = same.get(label, True) and (seen, arms) == reference
                    old = best.get(label, [dt, cpu])
                    best[label] = [min(old[0], dt), min(old[1], cpu)]
            print(
                f"{name}: chains={args.chains} ep_len={args.ep_len}, demo-sized random models, builtin env "
                f"64 px, 1 torch thread, best of {args.rounds} rounds, load average at start "
                f"{load:.1f}"
            )
            base_dt, base_cpu = best[settings[0][0]]
            for label, (dt, cpu) in best.items():
                # CPU seconds per chain too: on a shared machine the wall clock includes other jobs
                print(
                    f"  {label}: {args.chains / dt:6.3f} chains/s ({base_dt / dt:5.2f}x)  {dt:6.1f} s wall  "
                    f"{cpu / args.chains:6.3f} CPU s/chain ({base_cpu / cpu:5.2f}x)  identical results: {same[label]}"
                )


if __name__ == "__main__":
    main()
