"""Helpers for the viz tests: read an .rrd back with rerun's own reader; build small input files."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import h5py
import numpy as np

_LINE = re.compile(r"^(\S+) rows=(\d+) static=(True|False) timelines=\[(.*?)\] cols=\[(.*)\]$")


def rrd_entities(path: Path) -> dict[str, dict]:
    """{entity: {rows, static_rows, timelines, cols}} from RrdReader's chunk summary (rerun >= 0.32)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            from rerun.chunk import RrdReader
        except ImportError:  # rerun 0.32–0.40
            from rerun.experimental import RrdReader
    summary = RrdReader(path).stream().collect().summary()
    out: dict[str, dict] = {}
    for line in summary.splitlines():
        m = _LINE.match(line.strip())
        assert m, f"unexpected summary line: {line!r}"
        ent, rows, static, tls, cols = m.groups()
        e = out.setdefault(ent, {"rows": 0, "static_rows": 0, "timelines": set(), "cols": set()})
        e["static_rows" if static == "True" else "rows"] += int(rows)
        e["timelines"] |= {t.strip("' ") for t in tls.split(",") if t.strip()}
        e["cols"] |= {c.strip("' ") for c in cols.split(",") if c.strip()}
    return out


def n_blueprints(path: Path) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from rerun.chunk import RrdReader
    return len(RrdReader(path).blueprints())


def write_generated(path: Path, n: int = 3, t: int = 6, size: int = 16, cond: int = 2, seed: int = 0) -> Path:
    """A generated-goals file per the cross-area contract (BRIEF): generated/reference (N,T,H,W,3) uint8."""
    rng = np.random.default_rng(seed)
    ref = rng.integers(0, 256, size=(n, t, size, size, 3), dtype=np.uint8)
    gen = ref.copy()
    noise = rng.integers(-40, 41, size=(n, t - cond, size, size, 3))
    gen[:, cond:] = np.clip(gen[:, cond:].astype(int) + noise, 0, 255).astype(np.uint8)
    sdt = h5py.string_dtype("utf-8")
    with h5py.File(path, "w") as f:
        f.attrs.update(
            format="gevrm-generated", format_version=1, fps=15.0, condition_frames=cond, planner="test",
            steps=10, cfg_scale=1.0, created_by="test", source="x.h5",
        )  # fmt: skip
        f.create_dataset("generated", data=gen)
        f.create_dataset("reference", data=ref)
        f.create_dataset("instruction", data=[f"open the drawer {i}" for i in range(n)], dtype=sdt)
        f.create_dataset("task", data=["open_drawer"] * n, dtype=sdt)
        f.create_dataset("episode", data=np.arange(n, dtype=np.int64))
        f.create_dataset("start", data=np.arange(n, dtype=np.int64) * 10)
    return path


def two_clusters(n: int, dim: int, gap: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lab = np.repeat([0, 1], n // 2)
    x = rng.normal(size=(len(lab), dim))
    x[lab == 1, 0] += gap
    return x, lab


def write_embeddings(
    path: Path, gap: float, n: int = 60, dim: int = 16, seed: int = 0, goal_key: str = "z_hat"
) -> Path:
    """An embeddings file shaped like `gevrm embed`'s output: two tasks, ``gap`` apart in z and ẑ."""
    z, lab = two_clusters(n, dim, gap, seed)
    zg, _ = two_clusters(n, dim, gap, seed + 1)
    arrays = {
        "z": z.astype(np.float32),
        goal_key: zg.astype(np.float32),
        "episode": lab.astype(np.int64),
        "frame": np.arange(n, dtype=np.int64),
        "goal_frame": np.arange(n, dtype=np.int64) + 5,
        "task": np.asarray(["open_drawer", "turn_on_led"])[lab],
    }
    if path.suffix == ".npz":
        np.savez(path, **arrays)
    else:
        with h5py.File(path, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(
                    k,
                    data=v.astype(object) if k == "task" else v,
                    dtype=h5py.string_dtype() if k == "task" else None,
                )
    return path
