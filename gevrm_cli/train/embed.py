"""`gevrm embed`: export the state encodings z and ẑ of a trained policy for a dataset (t-SNE view).

For every sampled frame x_t of the dataset (every ``stride``-th row, at most ``max_samples``), the
goal frame x_goal is relabelled exactly as in training (same offsets, no augmentation), and the file
stores z = f_ψ(x_t)/‖·‖, ẑ = f_ψ'(x_goal)/‖·‖ (GEVRM paper, Eq. 1), their prototype cluster indices
(when the policy has state alignment), and where each came from:

    z (N, D) float32, z_hat (N, D) float32, episode (N,) int64, frame (N,) int64 (row of x_t),
    goal_frame (N,) int64, task (N,) str, instruction (N,) str, cluster_z / cluster_z_hat (N,) int64

Written as ``.npz`` or ``.h5`` (by the output suffix), atomically; attrs/keys ``checkpoint``,
``source``, ``format="gevrm-embeddings"``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gevrm_cli import checkpoint as ckpt
from gevrm_cli.config import from_dict
from gevrm_cli.data.loader import GoalSpec
from gevrm_cli.errors import ConfigError
from gevrm_cli.policies.gevrm.factory import load_policy_model
from gevrm_cli.progress import Progress, ensure
from gevrm_cli.train.clips import evenly_spaced
from gevrm_cli.train.policy import PolicyDataConfig, PolicyDataset
from gevrm_cli.utils import atomic_path

EMBED_FORMAT = "gevrm-embeddings"


@dataclasses.dataclass
class EmbedConfig:
    """What to embed."""

    checkpoint: str = ""
    """Policy checkpoint."""
    data: str = ""
    """gevrm HDF5 dataset."""
    out: str = "runs/embeddings.npz"
    """Output .npz or .h5."""
    goal: GoalSpec | None = None
    """Goal relabelling (None: the checkpoint's training setting)."""
    stride: int = 1
    """Embed every stride-th sample."""
    max_samples: int = 5000
    """At most this many samples (evenly spread)."""
    batch_size: int = 64
    """Frames per forward pass."""
    device: str = "cpu"
    """torch device."""
    seed: int = 0
    """Seed of the goal offsets and of the perturbation parameters."""
    perturb: str | None = None
    """Perturb current and goal frames before embedding (one of gevrm_cli.perturb.PERTURBATIONS; one
    parameter draw per episode, shared by its current and goal frames)."""

    def __post_init__(self) -> None:
        from gevrm_cli.perturb import PERTURBATIONS

        if self.perturb is not None and self.perturb not in PERTURBATIONS:
            raise ConfigError("perturb", self.perturb, f"must be one of {', '.join(PERTURBATIONS)}")
        if self.stride < 1 or self.max_samples < 1 or self.batch_size < 1:
            raise ConfigError(
                "stride/max_samples/batch_size",
                (self.stride, self.max_samples, self.batch_size),
                "must be >= 1",
            )
        if Path(self.out).suffix not in (".npz", ".h5", ".hdf5"):
            raise ConfigError("--out", self.out, "must end in .npz or .h5")


def export_embeddings(cfg: EmbedConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Embed ``cfg.data`` with the encoders of ``cfg.checkpoint``; return a summary (counts, path)."""
    model = load_policy_model(cfg.checkpoint, device=cfg.device)
    stored = ckpt.read_checkpoint_config(cfg.checkpoint)
    data_cfg = from_dict(PolicyDataConfig, stored.get("dataset", {}), prefix="dataset.")
    if cfg.goal is not None:
        data_cfg = dataclasses.replace(data_cfg, goal=cfg.goal)
    ds = PolicyDataset(
        cfg.data, data_cfg, model.config.horizon, model.config.image_size, seed=cfg.seed, resample_goals=False
    )
    idx = np.arange(0, len(ds), cfg.stride)
    if len(idx) > cfg.max_samples:
        idx = idx[evenly_spaced(len(idx), cfg.max_samples)]
    bar = ensure(progress)
    bar.start(len(idx), "embed")
    zs, zhs, eps, rows, goals, cz, czh, tasks, instr = [], [], [], [], [], [], [], [], []
    win = ds.windows
    perturb = _EpisodePerturbation(cfg.perturb, cfg.seed) if cfg.perturb else None
    with torch.no_grad():
        for start in range(0, len(idx), cfg.batch_size):
            items = [ds[int(i)] for i in idx[start : start + cfg.batch_size]]
            if perturb is not None:
                items = [perturb(it) for it in items]
            obs = torch.stack([it["obs"] for it in items]).float().div(255).to(cfg.device)  # (B, 3, S, S)
            goal = torch.stack([it["goal"] for it in items]).float().div(255).to(cfg.device)
            z, z_hat = model.encode(obs, goal)
            zs.append(z.cpu().numpy())
            zhs.append(z_hat.cpu().numpy())
            if model.alignment is not None:
                cz.append(model.alignment.assign(z).cpu().numpy())
                czh.append(model.alignment.assign(z_hat).cpu().numpy())
            for i, it in zip(idx[start : start + cfg.batch_size], items):
                eps.append(it["episode"])
                rows.append(it["row"])
                goals.append(it["row"] + it["goal_offset"])
                li = int(win.row_lang[int(i)])
                tasks.append(win.lang_task[li] if li >= 0 else "")
                instr.append(win.lang_ann[li] if li >= 0 else "")
            bar.advance(len(items))
    arrays: dict[str, np.ndarray] = {
        "z": np.concatenate(zs).astype(np.float32),
        "z_hat": np.concatenate(zhs).astype(np.float32),
        "episode": np.asarray(eps, np.int64),
        "frame": np.asarray(rows, np.int64),
        "goal_frame": np.asarray(goals, np.int64),
    }
    if cz:
        arrays["cluster_z"] = np.concatenate(cz).astype(np.int64)
        arrays["cluster_z_hat"] = np.concatenate(czh).astype(np.int64)
    meta = {"format": EMBED_FORMAT, "checkpoint": str(cfg.checkpoint), "source": str(cfg.data)}
    if cfg.perturb:
        meta["perturb"] = cfg.perturb
    _write(Path(cfg.out), arrays, tasks, instr, meta)
    summary: dict[str, Any] = {"out": cfg.out, "samples": len(eps), "dim": int(arrays["z"].shape[1])}
    if cz:
        same = float((arrays["cluster_z"] == arrays["cluster_z_hat"]).mean())
        summary["cluster_agreement"] = same  # current vs goal of the same trajectory
        summary["clusters_used"] = len(
            np.unique(np.concatenate([arrays["cluster_z"], arrays["cluster_z_hat"]]))
        )
    return summary


class _EpisodePerturbation:
    """The same perturbation parameters for every frame (current and goal) of one episode."""

    def __init__(self, kind: str, seed: int) -> None:
        self.kind, self.rng = kind, np.random.default_rng(seed)
        self.params: dict[int, dict[str, Any]] = {}

    def __call__(self, item: dict[str, Any]) -> dict[str, Any]:
        from gevrm_cli.perturb import apply_params, sample_params

        ep = int(item["episode"])
        if ep not in self.params:
            self.params[ep] = sample_params(self.kind, self.rng, tuple(item["obs"].shape[-2:]))
        p = self.params[ep]
        return {
            **item,
            "obs": apply_params(item["obs"], self.kind, p),
            "goal": apply_params(item["goal"], self.kind, p),
        }


def _write(
    out: Path, arrays: dict[str, np.ndarray], tasks: list[str], instr: list[str], meta: dict[str, str]
) -> None:
    with atomic_path(out, suffix=out.suffix) as tmp:
        if out.suffix == ".npz":
            np.savez(
                tmp,
                **arrays,
                task=np.asarray(tasks, dtype=str),
                instruction=np.asarray(instr, dtype=str),
                meta=np.asarray(json.dumps(meta)),
            )
        else:
            import h5py

            with h5py.File(tmp, "w") as f:
                for k, v in arrays.items():
                    f.create_dataset(k, data=v)
                sdt = h5py.string_dtype("utf-8")
                f.create_dataset("task", data=np.asarray(tasks, dtype=object), dtype=sdt)
                f.create_dataset("instruction", data=np.asarray(instr, dtype=object), dtype=sdt)
                f.attrs.update(meta)


__all__ = ["EMBED_FORMAT", "EmbedConfig", "export_embeddings"]
