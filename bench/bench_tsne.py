"""`gevrm viz tsne` speed: the default method against the exact numpy t-SNE, in the same run.

    python bench/bench_tsne.py [--points 1000] [--large 20000] [--dims 64] [--iters 1000]

Embeddings are synthetic policy-like encodings: 12 task clusters with a smooth drift along each
trajectory, L2-normalised as the policy's encoders output. Measured in one run:
  * exact numpy t-SNE of ``--points`` (the reference and baseline);
  * ``auto`` (exact torch below 3000 points, openTSNE Barnes–Hut below 10 000) of the same points,
    with the 10-NN neighbourhood preservation and KL divergence of both layouts;
  * openTSNE Barnes–Hut of the same points (what ``auto`` used before the torch method);
  * ``auto`` (openTSNE FFT at 10 000 points and more) of ``--large`` points.
Each line reports wall seconds and process CPU seconds (all threads): on a shared machine the CPU
time is the steadier figure. torch is imported before the clock starts (its import, about a second,
is printed; every ``gevrm`` command that embeds policy states has paid it already). Targets (issue 17): ≥ 10× faster at 1000 points, 20 000 points in
under 2 minutes, the same neighbourhoods.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gevrm_cli.viz.embeddings import neighbourhood_preservation
from gevrm_cli.viz.tsne import TSNEConfig, kl_divergence, resolve_method, tsne


def encodings(n: int, dims: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(12, dims))
    drift = rng.normal(size=(12, dims))
    task = rng.integers(0, 12, n)
    t = rng.uniform(0, 1, n)[:, None]
    x = centres[task] + 0.6 * t * drift[task] + 0.25 * rng.normal(size=(n, dims))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def timed(x: np.ndarray, cfg: TSNEConfig) -> tuple[np.ndarray, float, float]:
    w, c = time.perf_counter(), time.process_time()
    y = tsne(x, cfg)
    return y, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--large", type=int, default=20_000)
    ap.add_argument("--dims", type=int, default=64)
    ap.add_argument("--iters", type=int, default=1000)
    ap.add_argument("--skip-exact", action="store_true", help="Only the fast runs (no ratio).")
    args = ap.parse_args()
    res: dict[str, object] = {"points": args.points, "large": args.large, "iters": args.iters}
    t = time.perf_counter()
    import torch  # noqa: F401  (both fast paths use it; see the docstring)

    res["torch_import_s"] = time.perf_counter() - t
    print(f"import torch: {res['torch_import_s']:.2f} s (not counted below)", flush=True)
    x = encodings(args.points, args.dims)
    fast, fw, fc = timed(x, TSNEConfig(n_iter=args.iters, seed=0))
    method = resolve_method("auto", args.points)
    res[f"fast_{args.points}"] = {"method": method, "wall_s": fw, "cpu_s": fc}
    print(f"{method:5s} {args.points:6d} points: {fw:7.1f} s wall {fc:7.1f} s cpu", flush=True)
    if method != "bh":
        _, bw, bc = timed(x, TSNEConfig(n_iter=args.iters, seed=0, method="bh"))
        res[f"bh_{args.points}"] = {"wall_s": bw, "cpu_s": bc}
        print(f"bh    {args.points:6d} points: {bw:7.1f} s wall {bc:7.1f} s cpu", flush=True)
    if not args.skip_exact:
        ref, ew, ec = timed(x, TSNEConfig(n_iter=args.iters, seed=0, method="exact"))
        res[f"exact_{args.points}"] = {"wall_s": ew, "cpu_s": ec}
        print(f"exact {args.points:6d} points: {ew:7.1f} s wall {ec:7.1f} s cpu", flush=True)
        q = {
            "exact": {"knn10_kept": neighbourhood_preservation(x, ref), "kl": kl_divergence(x, ref)},
            method: {"knn10_kept": neighbourhood_preservation(x, fast), "kl": kl_divergence(x, fast)},
        }
        res["quality"] = q
        res["speedup_wall"], res["speedup_cpu"] = ew / fw, ec / fc
        print(
            f"speed-up {ew / fw:.1f}x wall, {ec / fc:.1f}x cpu (target >= 10x); 10-NN kept "
            f"{q['exact']['knn10_kept']:.3f} exact vs {q[method]['knn10_kept']:.3f}; KL "
            f"{q['exact']['kl']:.3f} vs {q[method]['kl']:.3f}",
            flush=True,
        )
    if args.large:
        xl = encodings(args.large, args.dims, seed=1)
        _, lw, lc = timed(xl, TSNEConfig(n_iter=args.iters, seed=0))
        res[f"fast_{args.large}"] = {"method": resolve_method("auto", args.large), "wall_s": lw, "cpu_s": lc}
        print(
            f"{resolve_method('auto', args.large):5s} {args.large:6d} points: {lw:7.1f} s wall {lc:7.1f} s cpu "
            "(target < 120 s)",
            flush=True,
        )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
