"""Loader and ingest throughput: random 16-frame windows/s from gevrm HDF5 (each codec) versus
reading the same windows from CALVIN's per-frame npz files and versus a memcpy of the same bytes
from RAM, all measured in one run; in this process and through 1 and 2 DataLoader worker
processes (gevrm's SharedDataLoader for every reader; the "torch DataLoader" rows repeat memcpy and
the first codec through torch's own DataLoader, whose per-batch transfer it replaces). Each reader
runs two passes and the second is timed (steady state).

    python bench/bench_loader.py [--frames 800] [--size 200] [--windows 160] [--rounds 3]

Targets (issue 17): >= 20x the npz baseline for the default codec, and >= 50 % of the memcpy rate.
Run it with ``nice -n 10`` on a shared machine; the ratios are what compare across runs.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np
import torch

from gevrm_cli.data.ingest.calvin import LOWDIM_SHAPES, CalvinOptions, ingest_calvin
from gevrm_cli.data.loader import WindowDataset
from gevrm_cli.data.reader import GevrmFile
from gevrm_cli.data.safe_pickle import load_npz
from gevrm_cli.data.shared_batches import SharedDataLoader
from gevrm_cli.testing.calvin import make_calvin_split

CAMS = ("rgb_static", "rgb_gripper")
LOWDIM = ("rel_actions", "robot_obs")
KEYS = CAMS + LOWDIM
CODECS = ("lz4", "zstd", "gzip", "lzf", "none", "jpeg")


class NpzWindows(torch.utils.data.Dataset):
    """CALVIN's layout: one npz per frame, a window is ``window`` file opens."""

    def __init__(self, root: Path, starts: list[int], window: int) -> None:
        self.root, self.starts, self.window = root, starts, window

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        frames = []
        for fid in range(self.starts[i], self.starts[i] + self.window):
            with np.load(self.root / f"episode_{fid:07d}.npz") as z:
                frames.append({k: z[k] for k in KEYS})
        return {k: torch.from_numpy(np.stack([f[k] for f in frames])) for k in KEYS}


class MemcpyWindows(torch.utils.data.Dataset):
    """The ceiling: the same window bytes copied out of arrays already in RAM (no decoding, no
    layout change; DataLoader workers share the arrays copy-on-write)."""

    def __init__(self, arrays: dict[str, np.ndarray], rows: list[int], window: int) -> None:
        self.arrays, self.rows, self.window = arrays, rows, window

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        r = self.rows[i]
        return {k: torch.from_numpy(a[r : r + self.window].copy()) for k, a in self.arrays.items()}


class Picked(torch.utils.data.Dataset):
    """A WindowDataset restricted to the benchmark's windows (same rows for every reader)."""

    def __init__(self, ds: WindowDataset, rows: list[int]) -> None:
        index = {int(r): i for i, r in enumerate(ds.rows)}
        self.ds, self.idx = ds, [index[r] for r in rows]

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.ds[self.idx[i]]


def rate(ds: torch.utils.data.Dataset, workers: int, batch: int, shared: bool = True) -> float:
    """Windows/s of the second of two passes (the first one warms up: files opened, low-dim arrays
    cached, workers forked, shared slots and the workers' heaps paged in). Workers: a persistent
    SharedDataLoader, or torch's own DataLoader with ``shared=False``."""
    if workers == 0:
        for i in range(len(ds)):
            ds[i]
        t0 = time.perf_counter()
        for i in range(len(ds)):
            ds[i]
        return len(ds) / (time.perf_counter() - t0)
    cls = SharedDataLoader if shared else torch.utils.data.DataLoader
    dl = cls(ds, batch_size=batch, num_workers=workers, persistent_workers=True, prefetch_factor=4)
    for _ in dl:
        pass
    t0 = time.perf_counter()
    for _ in dl:
        pass
    out = len(ds) / (time.perf_counter() - t0)
    del dl
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument("--size", type=int, default=200)
    ap.add_argument("--windows", type=int, default=160)
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument(
        "--workers", type=int, nargs="*", default=[0, 1, 2], help="DataLoader workers (0: in-process)"
    )
    ap.add_argument("--codecs", nargs="*", default=list(CODECS))
    ap.add_argument("--ingest-pairs", type=int, default=5, help="Interleaved 1-process / 2-worker ingests.")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        half = args.frames // 2
        segs = [(0, half - 1), (10_000, 10_000 + half - 1)]
        src = make_calvin_split(
            tmp / "training", segments=tuple(segs), static_size=args.size, gripper_size=84
        )
        picks = [
            (int(rng.integers(2)), int(rng.integers(0, half - args.window))) for _ in range(args.windows)
        ]
        starts = [segs[e][0] + o for e, o in picks]
        rows = [e * half + o for e, o in picks]
        outs, ingest_rate = {}, {}
        for codec in args.codecs:
            out = tmp / f"{codec}.h5"
            t0 = time.perf_counter()
            s = ingest_calvin(src, CalvinOptions(out=out, codec=codec))
            ingest_rate[codec] = s.frames / (time.perf_counter() - t0)
            outs[codec] = out
        with GevrmFile(outs[args.codecs[0]]) as f:
            arrays = {c: f.read_frames(c, 0, f.n_frames) for c in CAMS}
            arrays.update({k: np.asarray(f.read(k), np.float32) for k in LOWDIM})
        window_mib = sum(a[: args.window].nbytes for a in arrays.values()) / 2**20

        def readers() -> dict[str, torch.utils.data.Dataset]:
            r: dict[str, torch.utils.data.Dataset] = {
                "npz": NpzWindows(src, starts, args.window),
                "memcpy": MemcpyWindows(arrays, rows, args.window),
            }
            for codec in args.codecs:
                ds = WindowDataset(outs[codec], window=args.window, cameras=CAMS, keys=LOWDIM)
                r[codec] = Picked(ds, rows)
            if "lz4" in args.codecs:
                ds = WindowDataset(
                    outs["lz4"], window=args.window, cameras=CAMS, keys=LOWDIM, decode_threads=2
                )
                r["lz4 2 Blosc threads"] = Picked(ds, rows)
            return r

        # Interleaved rounds, best of each: the machine is shared, and a ratio should not depend
        # on which reader happened to run while something else was busy.
        best: dict[tuple[str, int], float] = {}
        for _ in range(args.rounds):
            for w in args.workers:
                for name, ds in readers().items():
                    if name.startswith("lz4 2") and w > 0:
                        continue  # workers already use both cores; one Blosc thread each
                    best[(name, w)] = max(best.get((name, w), 0.0), rate(ds, w, args.batch))
                    os.environ.pop("BLOSC_NTHREADS", None)  # decode_threads=2 set it process-wide
                    if w > 0 and name in ("memcpy", args.codecs[0]):  # the transfer SharedDataLoader replaces
                        key = (f"{name} torch DataLoader", w)
                        best[key] = max(best.get(key, 0.0), rate(ds, w, args.batch, shared=False))

        # Ingest with 2 worker processes vs 1 process, interleaved pairs, each in a fresh process
        # as `gevrm ingest` runs (this one holds every frame in RAM by now, which a fork copies
        # page tables of); the ratio is the median of the pairs' ratios.
        ing: dict[int, list[float]] = {0: [], 2: []}
        for _ in range(args.ingest_pairs):
            for w in ing:
                out = tmp / f"lz4_w{w}.h5"
                out.unlink(missing_ok=True)  # a fresh output: replacing a file also frees the old one's pages
                ing[w].append(_ingest_fps(src, out, w))
        pairs = sorted(b / a for a, b in zip(ing[0], ing[2]))

        load = os.getloadavg()
        print(
            f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
            f"{load[0]:.1f}/{load[1]:.1f}; {args.frames} frames, static {args.size}px + gripper 84px, "
            f"{args.windows} random {args.window}-frame windows ({window_mib:.2f} MiB each), best of {args.rounds} rounds"
        )
        head = "".join(f"{f'w={w} win/s':>12}{'x npz':>8}{'x memcpy':>10}" for w in args.workers)
        print(f"{'reader':<29}{head}{'ingest fr/s':>13}{'MiB':>8}")
        names = ["npz", "memcpy", *args.codecs] + (["lz4 2 Blosc threads"] if "lz4" in args.codecs else [])
        names += ["memcpy torch DataLoader", f"{args.codecs[0]} torch DataLoader"]
        for name in names:
            cells = ""
            for w in args.workers:
                r = best.get((name, w))
                if r is None:
                    cells += f"{'':>12}{'':>8}{'':>10}"
                    continue
                cells += f"{r:>12.1f}{r / best[('npz', w)]:>8.1f}{r / best[('memcpy', w)]:>10.2f}"
            extra = ""
            if name in outs:
                extra = f"{ingest_rate[name]:>13.0f}{outs[name].stat().st_size / 2**20:>8.1f}"
            elif name == "npz":
                extra = f"{'':>13}{sum(p.stat().st_size for p in src.glob('*.npz')) / 2**20:>8.1f}"
            label = name if name.split()[0] in ("npz", "memcpy") else f"hdf5 {name}"
            print(f"{label:<29}{cells}{extra}")
        ceiling = decode_ceiling(sorted(src.glob("episode_*.npz")))
        print(
            f"ingest lz4 (fresh processes, medians of {len(pairs)} pairs): 1 process {median(ing[0]):.0f} "
            f"frames/s, 2 worker processes {median(ing[2]):.0f} frames/s -> {median(pairs):.2f}x (pairs "
            f"{pairs[0]:.2f}-{pairs[-1]:.2f}); the frame reads alone in 2 plain processes: {ceiling:.2f}x "
            "(this machine's ceiling for the parallel part)"
        )


_INGEST = """
import sys, time
from pathlib import Path
from gevrm_cli.data.ingest.calvin import CalvinOptions, ingest_calvin
t0 = time.perf_counter()
s = ingest_calvin(Path(sys.argv[1]), CalvinOptions(out=Path(sys.argv[2]), workers=int(sys.argv[3])))
print(s.frames / (time.perf_counter() - t0))
"""


def _ingest_fps(src: Path, out: Path, workers: int) -> float:
    """Frames/s of one CALVIN ingest in a fresh interpreter (the import time is not counted)."""
    run = subprocess.run(
        [sys.executable, "-c", _INGEST, str(src), str(out), str(workers)],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(run.stdout.strip().splitlines()[-1])


def _read_frames(files: list[Path]) -> None:
    keys = [*LOWDIM_SHAPES, *CAMS]  # what ingest_calvin reads from each frame
    for f in files:
        load_npz(f, keys)


def decode_ceiling(files: list[Path], rounds: int = 2) -> float:
    """Speed-up of reading the same npz frames (what ingest workers do) in 2 forked processes
    over 1, best of ``rounds``: how far 2 cores go on this machine before any ingest overhead."""
    ctx = mp.get_context("fork")
    best = 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        _read_frames(files)
        one = time.perf_counter() - t0
        procs = [ctx.Process(target=_read_frames, args=(files[i::2],)) for i in range(2)]
        t0 = time.perf_counter()
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        best = max(best, one / (time.perf_counter() - t0))
    return best


if __name__ == "__main__":
    main()
