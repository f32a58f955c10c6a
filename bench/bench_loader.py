"""Loader and ingest throughput: random 16-frame windows/s from gevrm HDF5 (each codec) versus
reading the same windows from CALVIN's per-frame npz files, measured in one run.

    python bench/bench_loader.py [--frames 800] [--size 200] [--windows 200]

Target (issue 2): >= 10x the npz baseline for lossless 16-frame windows.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
from gevrm_cli.data.loader import WindowDataset
from gevrm_cli.data.samples import make_calvin_split

KEYS = ("rgb_static", "rgb_gripper", "rel_actions", "robot_obs")
CODECS = ("lz4", "zstd", "gzip", "lzf", "none", "jpeg")


def npz_windows(root: Path, starts: list[int], window: int) -> float:
    t0 = time.perf_counter()
    for s in starts:
        frames = []
        for fid in range(s, s + window):
            with np.load(root / f"episode_{fid:07d}.npz") as z:
                frames.append({k: z[k] for k in KEYS})
        {k: np.stack([f[k] for f in frames]) for k in KEYS}
    return len(starts) / (time.perf_counter() - t0)


def h5_windows(path: Path, rows: list[int], window: int) -> float:
    """Through the training loader (WindowDataset), as the stages read it."""
    ds = WindowDataset(path, window=window, cameras=KEYS[:2], keys=KEYS[2:])
    index = {int(r): i for i, r in enumerate(ds.rows)}
    ds[0]  # open the file (and cache low-dim arrays) before timing, as a persistent worker would
    t0 = time.perf_counter()
    for r in rows:
        ds[index[r]]
    return len(rows) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument("--size", type=int, default=200)
    ap.add_argument("--windows", type=int, default=200)
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        half = args.frames // 2
        src = make_calvin_split(
            tmp / "training",
            segments=((0, half - 1), (10_000, 10_000 + half - 1)),
            static_size=args.size,
            gripper_size=84,
        )
        segs = [(0, half - 1), (10_000, 10_000 + half - 1)]
        picks = [
            (int(rng.integers(2)), int(rng.integers(0, half - args.window))) for _ in range(args.windows)
        ]
        starts = [segs[e][0] + o for e, o in picks]
        rows = [e * half + o for e, o in picks]
        outs, ingest_rate = {}, {}
        for codec in CODECS:
            out = tmp / f"{codec}.h5"
            t0 = time.perf_counter()
            s = ingest_calvin(src, CalvinOptions(out=out, codec=codec))
            ingest_rate[codec] = s.frames / (time.perf_counter() - t0)
            outs[codec] = out
        # Interleaved rounds, best of each: the machine may be shared, and the ratio should not
        # depend on which reader happened to run while something else was busy.
        best = {"npz": 0.0, **{c: 0.0 for c in CODECS}}
        for _ in range(args.rounds):
            best["npz"] = max(best["npz"], npz_windows(src, starts, args.window))
            for codec in CODECS:
                best[codec] = max(best[codec], h5_windows(outs[codec], rows, args.window))
        base = best["npz"]
        print(
            f"machine: {__import__('platform').processor() or 'cpu'}, {__import__('os').cpu_count()} cores; {args.frames} frames {args.size}px; best of {args.rounds} rounds"
        )
        print(f"{'reader':<22}{'windows/s':>12}{'vs npz':>10}{'ingest frames/s':>18}{'MiB':>9}")
        print(
            f"{'per-frame npz':<22}{base:>12.1f}{1.0:>10.1f}{'':>18}{sum(p.stat().st_size for p in src.glob('*.npz')) / 2**20:>9.1f}"
        )
        for codec in CODECS:
            rate = best[codec]
            print(
                f"{'hdf5 ' + codec:<22}{rate:>12.1f}{rate / base:>10.1f}{ingest_rate[codec]:>18.0f}{outs[codec].stat().st_size / 2**20:>9.1f}"
            )
        out = tmp / "lz4_w2.h5"
        t0 = time.perf_counter()
        s = ingest_calvin(src, CalvinOptions(out=out, workers=2))
        print(f"ingest lz4 with 2 worker processes: {s.frames / (time.perf_counter() - t0):.0f} frames/s")


if __name__ == "__main__":
    main()
