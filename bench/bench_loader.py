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
        base = npz_windows(src, starts, args.window)
        print(
            f"machine: {__import__('platform').processor() or 'cpu'}, {__import__('os').cpu_count()} cores; {args.frames} frames {args.size}px"
        )
        print(f"{'reader':<22}{'windows/s':>12}{'vs npz':>10}{'ingest frames/s':>18}{'MiB':>9}")
        print(
            f"{'per-frame npz':<22}{base:>12.1f}{1.0:>10.1f}{'':>18}{sum(p.stat().st_size for p in src.glob('*.npz')) / 2**20:>9.1f}"
        )
        for codec in ("zstd", "lz4", "gzip", "lzf", "none", "jpeg"):
            out = tmp / f"{codec}.h5"
            t0 = time.perf_counter()
            s = ingest_calvin(src, CalvinOptions(out=out, codec=codec))
            ing = s.frames / (time.perf_counter() - t0)
            rate = h5_windows(out, rows, args.window)
            print(
                f"{'hdf5 ' + codec:<22}{rate:>12.1f}{rate / base:>10.1f}{ing:>18.0f}{out.stat().st_size / 2**20:>9.1f}"
            )
        out = tmp / "zstd_w2.h5"
        t0 = time.perf_counter()
        s = ingest_calvin(src, CalvinOptions(out=out, codec="zstd", workers=2))
        print(f"ingest zstd with 2 workers: {s.frames / (time.perf_counter() - t0):.0f} frames/s")


if __name__ == "__main__":
    main()
