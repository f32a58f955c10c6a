"""Shared by the ingest tests: kill an ingest mid-run, and compare two HDF5 files exactly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest


def h5_contents(path: Path) -> dict[str, object]:
    """Every dataset's values, plus the root attributes except the creation time."""
    out: dict[str, object] = {}
    with h5py.File(path, "r") as f:
        f.visititems(
            lambda name, obj: out.__setitem__(name, obj[...]) if isinstance(obj, h5py.Dataset) else None
        )
        out["attrs"] = {k: v for k, v in f.attrs.items() if k != "created_at"}
    return out


def assert_same_h5(a: Path, b: Path) -> None:
    ca, cb = h5_contents(a), h5_contents(b)
    assert ca.keys() == cb.keys()
    for k in ca:
        if k == "attrs":
            assert ca[k].keys() == cb[k].keys()
            for ak in ca[k]:
                x, y = ca[k][ak], cb[k][ak]
                assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, ak
        else:
            assert ca[k].shape == cb[k].shape and (ca[k] == cb[k]).all(), k


def kill_mid_run(code: str, out: Path, min_episodes: int = 2, delay: float = 0.4) -> None:
    """Run ``code`` (an ingest into ``out``) in a subprocess with a per-item delay and kill -9 it
    once ``min_episodes`` episodes are committed; the final file must not exist yet."""
    env = {**os.environ, "GEVRM_TEST_ITEM_DELAY": str(delay)}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    side = out.with_name(out.name + ".partial.json")
    t0 = time.time()
    try:
        while time.time() - t0 < 40:
            if side.exists():
                try:
                    if json.loads(side.read_text())["episodes"] >= min_episodes:
                        break
                except (ValueError, KeyError):
                    pass
            assert proc.poll() is None, f"ingest ended before the kill: {proc.stderr.read().decode()}"
            time.sleep(0.05)
        else:
            pytest.fail("ingest made no progress")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not out.exists() and out.with_name(out.name + ".partial").exists()
