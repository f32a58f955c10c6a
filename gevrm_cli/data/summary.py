"""What `gevrm info` shows: a plain-data summary of a gevrm HDF5 dataset."""

from __future__ import annotations

from collections import Counter
from typing import Any

from gevrm_cli.data.filters import plugin_filters
from gevrm_cli.data.reader import GevrmFile


def summarize(ds: GevrmFile) -> dict[str, Any]:
    lang = ds.lang
    stats = ds.stats
    per_task = Counter(lang.task)
    lengths = ds.episode_lengths
    raw = sum(int(v.nbytes) for v in [ds.f["frames"][k] for k in ds.keys]) if ds.keys else 0
    raw += sum(ds.n_frames * i["height"] * i["width"] * 3 for c in ds.cameras for i in [ds.camera_info(c)])
    size = ds.path.stat().st_size
    return {
        "path": str(ds.path),
        "format": ds.attrs.get("format"),
        "format_version": ds.version,
        "source_format": ds.attrs.get("source_format"),
        "fps": ds.fps,
        "created_by": ds.attrs.get("created_by"),
        "created_at": ds.attrs.get("created_at"),
        "gevrm_version": ds.attrs.get("gevrm_version"),
        "episodes": ds.n_episodes,
        "frames": ds.n_frames,
        "episode_length": {
            "min": int(lengths.min()),
            "mean": float(lengths.mean()),
            "max": int(lengths.max()),
        }
        if len(lengths)
        else {},
        "language_windows": len(lang),
        "empty_instructions": sum(1 for a in lang.ann if not a.strip()),
        "windows_per_task": dict(sorted(per_task.items())),
        "scenes": dict(Counter(ds.episode_scene)),
        "cameras": {c: ds.camera_info(c) for c in ds.cameras},
        "keys": {k: list(ds.f["frames"][k].shape[1:]) for k in ds.keys},
        "action_space": ds.attrs.get("action_space", {}),
        "bytes": size,
        "raw_bytes": raw,
        "compression_ratio": raw / size if size else 0.0,
        "stats": stats,
        "filter_plugins": {
            name: {"id": e["id"], "needs": e["needs"], "datasets": len(e["datasets"])}
            for name, e in plugin_filters(ds.f).items()
        },
    }
