"""Bridge/RLDS ingest throughput, measured in one run and printed as ratios.

    python bench/bench_ingest_bridge.py [--trajs 8] [--steps 30] [--workers 2]

* CRC-32C: gevrm's numpy row-parallel implementation vs the byte-at-a-time table loop (both pure
  Python/numpy; TFRecord needs one CRC per record, ~2.5 MB for a 4-camera 256x256 Bridge episode).
* raw Bridge ingest at the real 640x480 JPEG size, --resize 128, workers 0 vs --workers N.
* RLDS ingest (256x256 JPEG shards) frames/s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gevrm_cli.data.ingest.bridge import BridgeOptions, ingest_bridge
from gevrm_cli.data.ingest.tfrecord import _crc_update_py, crc32c
from gevrm_cli.testing.bridge import make_bridge_raw, make_bridge_rlds


def bench_crc(n_bytes: int) -> None:
    data = np.random.default_rng(0).integers(0, 256, n_bytes, dtype=np.uint8).tobytes()
    t0 = time.perf_counter()
    fast = crc32c(data)
    t_fast = time.perf_counter() - t0
    small = data[: n_bytes // 16]  # the loop is slow: time a sixteenth and scale
    t0 = time.perf_counter()
    _crc_update_py(0xFFFFFFFF, small)
    t_loop = (time.perf_counter() - t0) * 16
    assert fast == _crc_update_py(0xFFFFFFFF, data) ^ 0xFFFFFFFF
    mb = n_bytes / 2**20
    print(
        f"crc32c {mb:.1f} MiB: numpy rows {mb / t_fast:6.1f} MiB/s, byte loop {mb / t_loop:5.1f} MiB/s -> {t_loop / t_fast:.1f}x"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trajs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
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
        rfps = {0: 0.0, a.workers: 0.0}
        for _ in range(2):  # interleaved, best of two: the machine may be shared
            for w in rfps:
                s = ingest_bridge(rl, BridgeOptions(out=d / f"rlds{w}.h5", workers=w, overwrite=True))
                rfps[w] = max(rfps[w], s.frames_per_s)
        print(
            f"rlds 4x256x256 JPEG, {s.frames} frames: {rfps[0]:.0f} frames/s (1 process), "
            f"{rfps[a.workers]:.0f} frames/s ({a.workers} workers) -> {rfps[a.workers] / rfps[0]:.2f}x"
        )


if __name__ == "__main__":
    main()
