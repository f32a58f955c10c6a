"""Does the tiny CPU policy recipe learn? collect → ingest → train → offline error → closed loop.

    python bench/bench_policy_learning.py --out /tmp/bpl [--episodes 6] [--steps 1200] [--chains 5]
    python bench/bench_policy_learning.py --out /tmp/bpl --data play.h5 --val val.h5   # skip collect

1. Expert play in scene D at 64 px (`gevrm collect --hdf5`): a training split (seed 0) and a held-out
   validation split (seed 1, other initial states and task chains).
2. `gevrm train policy` with ``--recipe`` (default recipes/minicalvin/policy.yaml) and ``--set`` overrides.
3. Offline: EMA weights, temperature 0, on goal-relabelled samples of the *validation* split; the first
   action of each chunk against the expert's: MAE over the 6 end-effector dimensions and gripper sign
   accuracy. Baselines measured in the same run on the same samples: the training split's mean action
   (MAE) and the majority gripper sign. Printed ratio = policy MAE / mean-action MAE (< 1 is better).
4. Closed loop (``--chains`` > 0): `gevrm eval` on the builtin env, scene D, 64 px static camera,
   with the trained policy and oracle goals (an expert rollout of the same subtask; the goal is
   ``--goal-offset`` frames ahead of the current step), the scripted expert (upper bound) and
   ``random`` (floor), on the same chains; per-task success / attempts.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from gevrm_cli.cli.app import run
from gevrm_cli.config import load_config
from gevrm_cli.evaluation.runner import EvalConfig, run_eval
from gevrm_cli.train.policy import (
    GoalRelabelConfig,
    PolicyDataConfig,
    PolicyDataset,
    PolicyTrainConfig,
    load_policy_model,
    train_policy,
)


def collect(out: Path, episodes: int, seed: int, size: int) -> Path:
    h5 = out / "training.h5"
    if not h5.exists():
        argv = ["collect", "--scenes", "D", "--episodes", str(episodes), "--static-size", str(size)]
        argv += ["--gripper-size", "16", "--hdf5", "--seed", str(seed), "--out", str(out)]
        if run(argv) != 0:
            raise SystemExit(f"collect failed: {argv}")
    return h5


def offline(ckpt: str, train_h5: Path, val_h5: Path, n: int = 256) -> dict[str, float]:
    """First-action MAE / gripper accuracy on relabelled validation samples vs the mean-action baseline."""
    model = load_policy_model(ckpt)  # EMA weights
    dcfg = PolicyDataConfig(goal=GoalRelabelConfig(mode="uniform", min_offset=1, max_offset=20))
    h, s = model.config.horizon, model.config.image_size
    val = PolicyDataset(val_h5, dcfg, h, s, seed=123, resample_goals=False)
    train = PolicyDataset(train_h5, dcfg, h, s, seed=0, resample_goals=False)
    items = [val[int(i)] for i in np.linspace(0, len(val) - 1, min(n, len(val))).astype(int)]
    obs = torch.stack([it["obs"] for it in items]).float() / 255
    goal = torch.stack([it["goal"] for it in items]).float() / 255
    act = torch.stack([it["actions"] for it in items])[:, 0]  # (N, 7) first action
    with torch.no_grad():
        gen = torch.Generator().manual_seed(0)
        pred = model.postprocess(model.sample(obs, goal, temperature=0.0, generator=gen))[:, 0]
    mean = torch.from_numpy(train._all_actions()).mean(0)
    err = (pred[:, :6] - act[:, :6]).abs().mean().item()
    base = (mean[:6] - act[:, :6]).abs().mean().item()
    grip = (pred[:, 6] == act[:, 6].sign()).float().mean().item()
    pos = (act[:, 6] > 0).float().mean().item()
    return {
        "mae": err,
        "mae_mean_action": base,
        "ratio": err / base,
        "gripper_acc": grip,
        "gripper_majority": max(pos, 1 - pos),
        "samples": len(items),
    }


def closed_loop(policy: str, checkpoint: str | None, out: Path, chains: int, ep_len: int, size: int):
    cfg = EvalConfig(
        policy=policy,
        checkpoint=checkpoint,
        chains=chains,
        scene="D",
        static_size=size,
        gripper_size=16,
        ep_len=ep_len,
        out=out,
        overwrite=True,
    )
    arm = run_eval(cfg).report["arms"]["clean"]
    return {
        "avg_len": arm["avg_len"],
        "tasks": {t: f"{v['success']}/{v['total']}" for t, v in arm["task_info"].items()},
        "solved": sum(v["success"] for v in arm["task_info"].values()),
        "attempts": sum(v["total"] for v in arm["task_info"].values()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--data", type=Path, help="training HDF5 (skip collecting it)")
    ap.add_argument("--val", type=Path, help="validation HDF5 (skip collecting it)")
    ap.add_argument("--episodes", type=int, default=6, help="training play episodes (validation: 2)")
    ap.add_argument("--recipe", default="recipes/minicalvin/policy.yaml")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--steps", type=int, default=None, help="override train.steps")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--chains", type=int, default=5, help="closed-loop chains per policy (0: skip)")
    ap.add_argument("--ep-len", type=int, default=180, help="steps per subtask in closed loop")
    ap.add_argument("--goal-offset", type=int, default=4, help="oracle goal = expert frame t+1+offset")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    size = 64
    train_h5 = args.data or collect(args.out / "play", args.episodes, 0, size)
    val_h5 = args.val or collect(args.out / "val", 2, 1, size)

    overrides = [*args.overrides, "train.overwrite=true", f"train.out={args.out / 'policy'}"]
    if args.steps:
        overrides.append(f"train.steps={args.steps}")
    cfg = load_config(PolicyTrainConfig, args.recipe, overrides, data=str(train_h5))
    t0 = time.perf_counter()
    res = train_policy(cfg)
    train_s = time.perf_counter() - t0
    ckpt = res.checkpoint
    off = offline(ckpt, Path(train_h5), Path(val_h5))
    report = {"train_s": train_s, "steps": cfg.train.steps, "offline": off}
    print(
        f"train {cfg.train.steps} steps in {train_s:.0f} s | held-out first-action MAE {off['mae']:.3f} vs "
        f"mean action {off['mae_mean_action']:.3f}: ratio {off['ratio']:.2f} | gripper acc "
        f"{off['gripper_acc']:.2f} vs majority {off['gripper_majority']:.2f}",
        flush=True,
    )
    if args.chains > 0:
        yaml_path = args.out / "gevrm_oracle.yaml"
        yaml_path.write_text(
            f"checkpoint: {ckpt}\ngoals: oracle\naction_chunk: 2\ntemperature: 0.0\n"
            f"goal_offset: {args.goal_offset}\noracle_max_steps: {args.ep_len}\n"
        )
        cl = {}
        for name, pol, ck in (
            ("gevrm", "gevrm", str(yaml_path)),
            ("expert", "expert", None),
            ("random", "random", None),
        ):
            t1 = time.perf_counter()
            cl[name] = closed_loop(pol, ck, args.out / f"eval_{name}", args.chains, args.ep_len, size)
            cl[name]["s"] = time.perf_counter() - t1
            print(
                f"closed loop {name}: solved {cl[name]['solved']}/{cl[name]['attempts']} subtasks, "
                f"avg len {cl[name]['avg_len']:.2f} ({cl[name]['s']:.0f} s) {cl[name]['tasks']}",
                flush=True,
            )
        report["closed_loop"] = cl
    (args.out / "bench_policy_learning.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
