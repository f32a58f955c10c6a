"""t-SNE views of policy state encodings z (current) and ẑ (goal), one per checkpoint.

    emb = load_embeddings("runs/embeddings.npz")         # from `gevrm embed` (or any file with the arrays)
    layouts = {"SA": embed_2d(emb, cfg)}
    log_tsne(rec, layouts)

GEVRM paper, Fig. "Comparison of state representations" and Appendix Fig. (goal states): with state
alignment the clusters per task are tighter and a trajectory's states move smoothly, so each view is
drawn twice: coloured by task (an ``AnnotationContext`` names the classes) and by time within the
trajectory. Current and goal encodings share one t-SNE per checkpoint so they are comparable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gevrm_cli.errors import DatasetFormatError
from gevrm_cli.progress import Progress
from gevrm_cli.viz.png import colormap, palette, scatter
from gevrm_cli.viz.tsne import TSNEConfig, tsne

GOAL_KEYS = ("z_hat", "z_goal")  # `gevrm embed` writes z_hat; z_goal is accepted as an alias


@dataclass
class Embeddings:
    """Encodings with where each came from; ``z_goal`` rows pair with ``z`` rows."""

    z: np.ndarray
    z_goal: np.ndarray | None
    episode: np.ndarray
    frame: np.ndarray
    goal_frame: np.ndarray
    task: list[str]
    source: str = ""

    def __len__(self) -> int:
        return len(self.z)

    def subset(self, idx: np.ndarray) -> Embeddings:
        return Embeddings(
            self.z[idx],
            None if self.z_goal is None else self.z_goal[idx],
            self.episode[idx],
            self.frame[idx],
            self.goal_frame[idx],
            [self.task[i] for i in idx],
            self.source,
        )


def _strs(a: Any) -> list[str]:
    return [s.decode() if isinstance(s, bytes) else str(s) for s in np.asarray(a).reshape(-1)]


def load_embeddings(path: str | Path) -> Embeddings:
    """Read ``z``, ``z_hat``/``z_goal``, ``episode``, ``frame``, ``task`` (and ``goal_frame``) from .npz or .h5."""
    path = Path(path)
    if not path.exists():
        raise DatasetFormatError(path, "file not found (make one with `gevrm embed CKPT --data X.h5`)")
    arrays: dict[str, Any] = {}
    source = ""
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        if "meta" in arrays:
            source = str(json.loads(str(arrays["meta"])).get("checkpoint", ""))
    else:
        import h5py

        try:
            with h5py.File(path, "r") as f:
                arrays = {k: f[k][...] for k in f if isinstance(f[k], h5py.Dataset)}
                source = str(f.attrs.get("checkpoint", ""))
        except OSError as e:
            raise DatasetFormatError(
                path, f"not a readable .npz or HDF5 file: {str(e).splitlines()[0]}"
            ) from None
    missing = [k for k in ("z", "episode", "frame", "task") if k not in arrays]
    if missing:
        raise DatasetFormatError(path, f"missing arrays {missing} (expected z, z_hat, episode, frame, task)")
    z = np.asarray(arrays["z"], np.float32)
    if z.ndim != 2 or len(z) == 0:
        raise DatasetFormatError(path, f"'z' must be a non-empty (N, D) array, got shape {z.shape}")
    n = len(z)
    goal = next((np.asarray(arrays[k], np.float32) for k in GOAL_KEYS if k in arrays), None)
    cols = {k: np.asarray(arrays[k]) for k in ("episode", "frame")}
    task = _strs(arrays["task"])
    for k, v in [*cols.items(), ("task", task), *([("z_hat", goal)] if goal is not None else [])]:
        if len(v) != n:
            raise DatasetFormatError(path, f"'{k}' has {len(v)} rows, 'z' has {n}")
    frame = cols["frame"].astype(np.int64)
    goal_frame = np.asarray(arrays.get("goal_frame", frame), np.int64)
    return Embeddings(z, goal, cols["episode"].astype(np.int64), frame, goal_frame, task, source)


def subsample(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted random row indices, at most ``max_points``."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def time_in_trajectory(episode: np.ndarray, task: list[str], frame: np.ndarray) -> np.ndarray:
    """Each frame's position in [0, 1] within its (episode, task) trajectory among the samples."""
    keys = np.asarray([f"{e}|{t}" for e, t in zip(episode, task)])
    out = np.zeros(len(frame))
    for k in np.unique(keys):
        m = keys == k
        lo, hi = frame[m].min(), frame[m].max()
        out[m] = (frame[m] - lo) / (hi - lo) if hi > lo else 0.0
    return out


@dataclass
class Layout:
    """2-D t-SNE coordinates of one checkpoint's current (and goal) encodings."""

    current: np.ndarray
    goal: np.ndarray | None
    emb: Embeddings


def embed_2d(emb: Embeddings, cfg: TSNEConfig | None = None, progress: Progress | None = None) -> Layout:
    """One joint t-SNE of [z; ẑ] (rows L2-normalised as the policy's encoders output)."""
    x = emb.z if emb.z_goal is None else np.concatenate([emb.z, emb.z_goal])
    xy = tsne(x, cfg, progress)
    n = len(emb)
    return Layout(xy[:n], None if emb.z_goal is None else xy[n:], emb)


def nearest_neighbours(x: np.ndarray, k: int, block: int = 1024) -> np.ndarray:
    """(N, k) indices of each row's k nearest other rows, nearest first; in row blocks, so 20 000
    points need 20 000 × block distances at a time rather than N²."""
    x = np.asarray(x, np.float64)
    sq = (x * x).sum(1)
    out = np.empty((len(x), k), np.int64)
    for a in range(0, len(x), block):
        d = sq[a : a + block, None] + sq[None, :] - 2.0 * (x[a : a + block] @ x.T)
        d[np.arange(len(d)), np.arange(a, a + len(d))] = np.inf
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < len(x) - 1 else np.argsort(d, axis=1)[:, :k]
        order = np.argsort(np.take_along_axis(d, part, 1), axis=1)
        out[a : a + block] = np.take_along_axis(part, order, 1)
    return out


def neighbourhood_preservation(x: np.ndarray, xy: np.ndarray, k: int = 10) -> float:
    """Mean fraction of each point's k nearest neighbours in ``x`` that are also among its k
    nearest in the layout ``xy`` (1 = every neighbourhood kept)."""
    a, b = nearest_neighbours(x, k), nearest_neighbours(xy, k)
    return float(np.mean([len(set(p) & set(q)) / k for p, q in zip(a.tolist(), b.tolist())]))


def knn_accuracy(xy: np.ndarray, labels: list[str], k: int = 5) -> float:
    """Leave-one-out k-NN task accuracy in the 2-D layout: a number for 'better clusters' (SA vs no SA)."""
    n = len(xy)
    if n < 2:
        return float("nan")
    k = min(k, n - 1)
    nbr = nearest_neighbours(xy, k)
    lab = np.asarray(labels)
    hits = 0
    for i in range(n):
        vals, counts = np.unique(lab[nbr[i]], return_counts=True)
        hits += int(vals[np.argmax(counts)] == lab[i])
    return hits / n


def task_classes(layouts: dict[str, Layout]) -> list[str]:
    return sorted({t for lay in layouts.values() for t in lay.emb.task})


def log_tsne(rec: Any, layouts: dict[str, Layout], radius: float = 0.0) -> dict[str, Any]:
    """Log every layout static under ``tsne/<name>/by_task|by_time/current|goal``; return per-view stats."""
    import rerun as rr

    classes = task_classes(layouts)
    cid = {t: i for i, t in enumerate(classes)}
    colors = palette(len(classes))
    rec.log(
        "tsne",
        rr.AnnotationContext(
            [(i, t or "(none)", tuple(int(v) for v in colors[i])) for i, t in enumerate(classes)]
        ),
        static=True,
    )
    summary: dict[str, Any] = {"tasks": len(classes)}
    for name, lay in layouts.items():
        e = lay.emb
        ids = np.asarray([cid[t] for t in e.task], np.uint16)
        parts = [("current", lay.current, e.frame, "")]
        if lay.goal is not None:
            parts.append(("goal", lay.goal, e.goal_frame, "goal "))
        span = float(np.ptp(np.concatenate([p[1] for p in parts]), axis=0).max()) or 1.0
        r = radius or span / 250.0
        for part, xy, frames, prefix in parts:
            labels = [f"{prefix}ep {ep} frame {fr} · {t}" for ep, fr, t in zip(e.episode, frames, e.task)]
            # Goals are drawn larger so the two sets stay distinguishable in one view.
            rad = r * (1.6 if part == "goal" else 1.0)
            rec.log(
                f"tsne/{name}/by_task/{part}",
                rr.Points2D(xy, class_ids=ids, labels=labels, radii=rad, show_labels=False),
                static=True,
            )
            tcol = colormap(time_in_trajectory(e.episode, e.task, frames))
            rec.log(
                f"tsne/{name}/by_time/{part}",
                rr.Points2D(xy, colors=tcol, labels=labels, radii=rad, show_labels=False),
                static=True,
            )
            summary[f"{name}/{part}_points"] = len(xy)
            summary[f"{name}/{part}_knn_task_acc"] = round(knn_accuracy(xy, e.task), 4)
    return summary


def tsne_png(layouts: dict[str, Layout], path: str | Path, size: int = 480) -> Path:
    """Static fallback: per checkpoint, by-task (top) and by-time (bottom) scatter plots side by side."""
    from gevrm_cli.viz.png import legend, side_by_side, stack_rows, write_png

    classes = task_classes(layouts)
    cid = {t: i for i, t in enumerate(classes)}
    colors = palette(len(classes))
    cols = []
    for name, lay in layouts.items():
        e = lay.emb
        xy = lay.current if lay.goal is None else np.concatenate([lay.current, lay.goal])
        tasks = e.task if lay.goal is None else e.task + e.task
        frames = e.frame if lay.goal is None else np.concatenate([e.frame, e.goal_frame])
        eps = e.episode if lay.goal is None else np.concatenate([e.episode, e.episode])
        by_task = scatter(xy, colors[[cid[t] for t in tasks]], size=size, title=f"{name}: by task")
        by_time = scatter(
            xy, colormap(time_in_trajectory(eps, tasks, frames)), size=size, title=f"{name}: by time"
        )
        cols.append(stack_rows([by_task, by_time]))
    notes = ["by time: viridis, dark = start", "of the subtask, bright = its end"]
    if any(lay.goal is not None for lay in layouts.values()):
        # every frame of a window shares its goal frame, so goal embeddings coincide per window
        notes += [
            "goal embeddings (z-hat): one point",
            "per language window (its frames",
            "share one goal frame)",
        ]
    key = legend(
        [(t, tuple(int(v) for v in colors[cid[t]])) for t in classes], cols[0].shape[0], tuple(notes)
    )
    return write_png(path, side_by_side([*cols, key]))


__all__ = [
    "Embeddings",
    "Layout",
    "embed_2d",
    "knn_accuracy",
    "load_embeddings",
    "log_tsne",
    "nearest_neighbours",
    "neighbourhood_preservation",
    "subsample",
    "time_in_trajectory",
    "tsne_png",
]
