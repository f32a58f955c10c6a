"""Bridge/RLDS ingest throughput, measured in one run and printed as ratios.

    python bench/bench_ingest_bridge.py [--trajs 20] [--steps 30] [--workers 2] [--rounds 3]

* CRC-32C: gevrm's numpy row-parallel implementation vs the byte-at-a-time table loop (both pure
  Python/numpy; TFRecord needs one CRC per record, ~2.5 MB for a 4-camera 256x256 Bridge episode).
* raw Bridge ingest at the real 640x480 JPEG size, --resize 128, workers 0 vs --workers N.
* RLDS ingest (256x256 JPEG shards, 2 real + 2 all-zero dummy cameras as Bridge has them),
  1 process vs --workers N, interleaved, best of --rounds; and the share of an 84-frame RLDS
  ingest spent on image statistics. Targets (issue 17): >= 1.6x with 2 workers, statistics
  < 10 % of ingest.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge
from gevrm_cli.data.ingest.tfrecord import _crc_update_py, crc32c, crc32c_numpy
from gevrm_cli.data.writer import DatasetWriter
from gevrm_cli.testing.bridge import make_bridge_raw, make_bridge_rlds


def bench_crc(n_bytes: int) -> None:
    data = np.random.default_rng(0).integers(0, 256, n_bytes, dtype=np.uint8).tobytes()
    t0 = time.perf_counter()
    fast = crc32c(data)
    t_fast = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = crc32c_numpy(data)
    t_rows = time.perf_counter() - t0
    small = data[: n_bytes // 16]  # the loop is slow: time a sixteenth and scale
    t0 = time.perf_counter()
    _crc_update_py(0xFFFFFFFF, small)
    t_loop = (time.perf_counter() - t0) * 16
    assert fast == rows == _crc_update_py(0xFFFFFFFF, data) ^ 0xFFFFFFFF
    mb = n_bytes / 2**20
    print(
        f"crc32c {mb:.1f} MiB: default (google-crc32c) {mb / t_fast:7.1f} MiB/s, numpy rows {mb / t_rows:6.1f} MiB/s, "
        f"byte loop {mb / t_loop:5.1f} MiB/s -> {t_rows / t_fast:.1f}x and {t_loop / t_rows:.1f}x"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trajs", type=int, default=20)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    bench_crc(4 * 2**20)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        src = make_bridge_raw(d / "raw", lengths=(a.steps,) * a.trajs, cameras=1, size=(480, 640))
        fps = {}
        for w in (0, a.workers):
            s = ingest_bridge(src, BridgeOptions(out=d / f"raw{w}.h5", resize=(128, 128), workers=w))
            fps[w] = s.frames_per_s
        print(
            f"raw 640x480 -> 128x128: {fps[0]:.0f} frames/s (1 process), {fps[a.workers]:.0f} frames/s ({a.workers} workers) -> {fps[a.workers] / fps[0]:.2f}x"
        )
        rl = make_bridge_rlds(d / "rlds", train=((a.steps,) * a.trajs,), val=(), size=256)
        rfps: dict[int, list[float]] = {0: [], a.workers: []}
        for _ in range(a.rounds):  # interleaved pairs: the ratio of each pair, then the median
            for w in rfps:
                (d / f"rlds{w}.h5").unlink(missing_ok=True)  # fresh outputs, as a first ingest writes
                s = ingest_bridge(rl, BridgeOptions(out=d / f"rlds{w}.h5", workers=w))
                rfps[w].append(s.frames_per_s)
        ratios = sorted(b / a_ for a_, b in zip(rfps[0], rfps[a.workers]))
        print(
            f"rlds 4x256x256 JPEG (2 real + 2 dummy cameras), {s.frames} frames: median {median(rfps[0]):.0f} "
            f"frames/s (1 process), {median(rfps[a.workers]):.0f} frames/s ({a.workers} workers) -> "
            f"median of {a.rounds} paired ratios {median(ratios):.2f}x (range {ratios[0]:.2f}-{ratios[-1]:.2f})"
        )
        small = make_bridge_rlds(d / "rlds84", train=((28, 28, 28),), val=(), size=256)
        spent = {"stats": 0.0}
        real = DatasetWriter._camera_stats

        def timed(self: DatasetWriter, *args: Any) -> Any:
            t0 = time.perf_counter()
            out = real(self, *args)
            spent["stats"] += time.perf_counter() - t0
            return out

        DatasetWriter._camera_stats = timed  # type: ignore[method-assign]
        best = None
        for _ in range(a.rounds):
            spent["stats"] = 0.0
            (d / "rlds84.h5").unlink(missing_ok=True)
            t0 = time.perf_counter()
            s = ingest_bridge(small, BridgeOptions(out=d / "rlds84.h5"))
            total = time.perf_counter() - t0
            if best is None or total < best[0]:
                best = (total, spent["stats"])
        DatasetWriter._camera_stats = real  # type: ignore[method-assign]
        assert best is not None
        print(
            f"rlds {s.frames} frames, 1 process: ingest {best[0]:.2f} s, image statistics {best[1]:.3f} s "
            f"({100 * best[1] / best[0]:.1f} %)"
        )


if __name__ == "__main__":
    main()
