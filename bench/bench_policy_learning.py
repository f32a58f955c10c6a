"""Learning curves of the embedded benchmark's policies: first-subtask success against training time
and against the number of demonstrations, through the commands a user runs.

    python bench/bench_policy_learning.py --out runs/bpl                       # state + visual, scene A
    python bench/bench_policy_learning.py --out runs/bpl --kinds state --demos 30,60,120 --steps 2000
    python bench/bench_policy_learning.py --out runs/bpl --data chains_a.h5    # skip collection

1. `gevrm collect --mode chains --scenes A --episodes N --hdf5`: expert chains from CALVIN's
   evaluation start states (reused when OUT/data exists).
2. For each kind (``state``: recipes/minicalvin/policy_state.yaml, ``visual``: policy.yaml) and each
   number of demonstration chains in ``--demos`` (`--set dataset.max_episodes=K`): one `gevrm train
   policy` run with a checkpoint at every ``--steps`` value; training minutes at each checkpoint come
   from the run's metrics.jsonl.
3. Every checkpoint: `gevrm eval` on ``--chains`` chains of scene A (a training scene), 360 steps per
   subtask, the visual policy with the subtask's final expert frame as goal (goal_select=final) at
   ``--temperature``; first-subtask success with a Wilson 95 % interval.

Everything is written to OUT/curve.json; the table is printed at the end. The machine is shared in
development: the minutes are wall-clock minutes of this run (compare within one run).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes" / "minicalvin"
RECIPE = {"state": "policy_state.yaml", "visual": "policy.yaml"}


def gevrm(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "gevrm_cli", *args], check=True, stdout=subprocess.DEVNULL)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def train_minutes(run: Path) -> dict[int, float]:
    out = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "elapsed_s" in r:
            out[int(r["step"])] = float(r["elapsed_s"]) / 60
    return out


def evaluate(ckpt: Path, out: Path, chains: int, temperature: float, scene: str) -> dict:
    agent = out / "agent.yaml"
    out.mkdir(parents=True, exist_ok=True)
    agent.write_text(
        f"checkpoint: {ckpt}\ngoals: oracle\ngoal_select: final\nreplan_every: 20\n"
        f"action_chunk: 1\ntemperature: {temperature}\n"
    )
    gevrm("eval", "--policy", "gevrm", "--checkpoint", str(agent), "--chains", str(chains), "--scene", scene,
          "--static-size", "64", "--gripper-size", "32", "--ep-len", "360", "--out", str(out / "eval"),
          "--workers", "2", "--overwrite")  # fmt: skip
    arm = json.loads((out / "eval" / "results.json").read_text())["arms"]["clean"]
    k = round(arm["chain_sr"]["1"] * arm["n"])
    return {"first": k, "n": arm["n"], "ci95": wilson(k, arm["n"]), "avg_len": arm["avg_len"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=None, help="an existing chains HDF5 (skips collection)")
    ap.add_argument("--collect-chains", type=int, default=120)
    ap.add_argument("--kinds", default="state,visual")
    ap.add_argument("--demos", default="30,60,120", help="demonstration chains per run (first K episodes)")
    ap.add_argument(
        "--steps", default="500,1000,2000", help="checkpoints to evaluate (the last = run length)"
    )
    ap.add_argument("--chains", type=int, default=20, help="evaluation chains per checkpoint")
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--scene", default="A")
    args = ap.parse_args()
    steps = sorted(int(s) for s in args.steps.split(","))
    data = args.data
    if data is None:
        data = args.out / "data" / "training.h5"
        if not data.exists():
            gevrm("collect", "--scenes", args.scene, "--mode", "chains", "--episodes", str(args.collect_chains),
                  "--tasks-per-episode", "5", "--out", str(args.out / "data"), "--static-size", "64",
                  "--gripper-size", "32", "--workers", "2", "--hdf5", "--overwrite")  # fmt: skip
    rows = []
    for kind in args.kinds.split(","):
        for demos in (int(d) for d in args.demos.split(",")):
            run = args.out / f"{kind}-{demos}"
            if not (run / "checkpoints" / f"{steps[-1]:08d}").exists():
                every = math.gcd(*steps)
                gevrm("train", "policy", "--recipe", str(RECIPES / RECIPE[kind]), "--data", str(data),
                      "--out", str(run), "--steps", str(steps[-1]), "--set", f"dataset.max_episodes={demos}",
                      "--set", f"train.ckpt_every={every}", "--set", f"train.keep_last={steps[-1] // every}",
                      "--overwrite")  # fmt: skip
            minutes = train_minutes(run)
            for s in steps:
                ckpt = run / "checkpoints" / f"{s:08d}"
                res = evaluate(ckpt, run / f"eval-{s}", args.chains, args.temperature, args.scene)
                rows.append(
                    {
                        "kind": kind,
                        "demos": demos,
                        "steps": s,
                        "train_min": round(minutes.get(s, 0.0), 1),
                        **res,
                    }
                )
                print(json.dumps(rows[-1]), flush=True)
    (args.out / "curve.json").write_text(json.dumps({"args": vars(args) | {"out": str(args.out), "data": str(data)},
                                                     "rows": rows}, indent=1))  # fmt: skip
    print(f"\n{'kind':8} {'demos':>5} {'steps':>6} {'train min':>9}  first subtask (95% CI)")
    for r in rows:
        lo, hi = r["ci95"]
        print(f"{r['kind']:8} {r['demos']:5d} {r['steps']:6d} {r['train_min']:9.1f}  "
              f"{r['first']}/{r['n']} ({100 * lo:.0f}-{100 * hi:.0f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
