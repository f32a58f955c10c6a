"""`gevrm viz dataset` logging speed and .rrd size for a long episode, versus per-frame raw logging.

    python bench/bench_viz.py [--frames 10000] [--baseline-frames 1000] [--codec zstd|jpeg]

Builds a synthetic CALVIN-shaped episode (rgb_static 200², rgb_gripper 84², actions, rel_actions,
robot_obs, scene_obs, a language window every 64 frames) with DatasetWriter in a temporary folder,
then logs it two ways in the same run:
  * gevrm: ``log_dataset`` (JPEG EncodedImage + batched ``send_columns``), all frames;
  * baseline: LeRobot's ``lerobot-dataset-viz`` pattern (ecosystem.md §1.4): per frame ``set_time`` +
    ``rr.log(rr.Image(raw))`` + ``rr.log(rr.Scalars(...))``, on ``--baseline-frames`` frames, and
    scaled per frame.
Target (issue 7): a 10k-frame episode logs in seconds and the .rrd stays small.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gevrm_cli.data.reader import open_dataset
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.testing.calvin import synthetic_frames
from gevrm_cli.viz.dataset import log_dataset, select_segments
from gevrm_cli.viz.sinks import SinkOptions, open_recording


def build(path: Path, frames: int, codec: str) -> None:
    rng = np.random.default_rng(0)
    w = DatasetWriter(path, source_format="calvin", fps=30, codec=codec)
    w.begin_episode(source="bench", scene="D")
    for a in range(0, frames, 500):
        n = min(500, frames - a)
        w.append(
            {
                "actions": rng.normal(size=(n, 7)),
                "rel_actions": rng.uniform(-1, 1, (n, 7)),
                "robot_obs": rng.normal(size=(n, 15)),
                "scene_obs": rng.normal(size=(n, 24)),
            },
            {
                "rgb_static": synthetic_frames(n, 200, 200, rng, phase=a * 0.15),
                "rgb_gripper": synthetic_frames(n, 84, 84, rng, phase=a * 0.1),
            },
        )
    w.end_episode()
    for s in range(0, frames - 64, 64):
        w.add_lang(episode=0, start=s, end=s + 64, ann=f"instruction {s // 64}", task="open_drawer")
    w.finalize()


def baseline(path: Path, rrd: Path, frames: int) -> float:
    """Seconds per frame for LeRobot-style per-frame raw logging."""
    import rerun as rr

    with open_dataset(path) as ds, open_recording("gevrm-bench", SinkOptions(save=rrd)) as rec:
        t0 = time.perf_counter()
        for a in range(0, frames, 256):
            b = min(a + 256, frames)
            cams = {c: ds.read_frames(c, a, b) for c in ds.cameras}
            low = {k: ds.read(k, a, b) for k in ("actions", "rel_actions", "robot_obs", "scene_obs")}
            for i in range(b - a):
                rec.set_time("frame", sequence=a + i)
                for c, imgs in cams.items():
                    rec.log(f"cameras/{c}", rr.Image(imgs[i]))
                for k, v in low.items():
                    rec.log(k, rr.Scalars(v[i]))
        rec.flush()
        return (time.perf_counter() - t0) / frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--baseline-frames", type=int, default=1000)
    ap.add_argument("--codec", default="zstd")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        h5 = Path(tmp) / "long.h5"
        t0 = time.perf_counter()
        build(h5, args.frames, args.codec)
        print(f"built {args.frames}-frame episode ({args.codec}) in {time.perf_counter() - t0:.1f} s, "
              f"{h5.stat().st_size / 2**20:.1f} MiB")  # fmt: skip
        rrd = Path(tmp) / "gevrm.rrd"
        with open_dataset(h5) as ds:
            t0 = time.perf_counter()
            with open_recording("gevrm-bench", SinkOptions(save=rrd)) as rec:
                counts = log_dataset(rec, ds, select_segments(ds, episode=0))
            t_ours = time.perf_counter() - t0
        size_ours = rrd.stat().st_size
        print(f"gevrm viz dataset: {counts['frames']} frames, {counts['images']} images in {t_ours:.2f} s "
              f"({counts['frames'] / t_ours:,.0f} frames/s), .rrd {size_ours / 2**20:.1f} MiB "
              f"({size_ours / counts['frames'] / 1024:.1f} KiB/frame)")  # fmt: skip
        base_rrd = Path(tmp) / "baseline.rrd"
        nb = min(args.baseline_frames, args.frames)
        spf = baseline(h5, base_rrd, nb)
        bpf = base_rrd.stat().st_size / nb
        print(f"baseline (per-frame raw rr.Image, {nb} frames): {1 / spf:,.0f} frames/s, "
              f"{bpf / 1024:.1f} KiB/frame → {spf * args.frames:.1f} s and {bpf * args.frames / 2**20:.0f} MiB "
              f"for {args.frames} frames")  # fmt: skip
        print(
            f"ratios: speed {spf * counts['frames'] / t_ours:.1f}x faster, size {bpf * counts['frames'] / size_ours:.1f}x smaller"
        )


if __name__ == "__main__":
    main()
