"""Evaluation throughput: CALVIN chains per hour with 1 vs 2 worker processes (ratio in the same run).

Random policy on the builtin env with CALVIN's camera sizes (static 200, gripper 84), a short step
budget so each chain is one failed subtask of ``--ep-len`` steps: rendering dominates, as in a real eval.

    python bench/bench_eval.py --chains 4 --ep-len 60
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from gevrm_cli.evaluation.runner import EvalConfig, run_eval


def measure(workers: int, chains: int, ep_len: int, root: Path) -> tuple[float, dict]:
    cfg = EvalConfig(policy="random", chains=chains, ep_len=ep_len, workers=workers, out=root / f"w{workers}")
    t0 = time.perf_counter()
    result = run_eval(cfg)
    return time.perf_counter() - t0, result.report["calvin_results"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--ep-len", type=int, default=60)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_eval(EvalConfig(policy="random", chains=1, ep_len=2, out=root / "warm"))  # imports, metadata
        t1, r1 = measure(1, args.chains, args.ep_len, root)
        t2, r2 = measure(2, args.chains, args.ep_len, root)
    steps = args.chains * args.ep_len
    print(f"chains={args.chains} ep_len={args.ep_len} (static 200 + gripper 84, tiny renderer)")
    print(f"workers=1: {t1:6.1f} s  {3600 * args.chains / t1:8.1f} chains/h  {steps / t1:6.1f} steps/s")
    print(f"workers=2: {t2:6.1f} s  {3600 * args.chains / t2:8.1f} chains/h  {steps / t2:6.1f} steps/s")
    print(f"speed-up 2 vs 1 workers: {t1 / t2:.2f}x   identical results: {r1 == r2}")


if __name__ == "__main__":
    main()
