"""Per-metric accumulators of the streaming pass in ``run.py``: ``update(batch)`` per batch of
videos, then ``result()`` for the summaries and ``video_record(v)`` for each video's own scores.

FID/FVD keep float64 running sums (one ``FeatureStats`` per side and split), so memory does not
grow with the number of videos; LPIPS/SSIM/PSNR keep one value per (video, frame).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from gevrm_cli.metrics import report
from gevrm_cli.metrics.frechet import FeatureStats, frechet_from_stats
from gevrm_cli.metrics.fvd import FVD_DIM, FVD_FRAMES, FVDProtocol, select_clip
from gevrm_cli.metrics.lpips import uint8_to_lpips_input
from gevrm_cli.metrics.ssim_psnr import psnr_uint8, ssim_uint8

Score = Callable[..., torch.Tensor]
StatPairs = list[tuple[FeatureStats, FeatureStats]]
"""(generated, reference) running sums, one pair per split or per timestep."""


@dataclass(frozen=True)
class Batch:
    """Videos ``i:j`` of both sides, scored frames only: ``g``/``r`` (b, Te, H, W, 3) uint8 and
    ``fg``/``fr`` the same frames flattened to (b·Te, H, W, 3)."""

    i: int
    j: int
    g: torch.Tensor
    r: torch.Tensor
    fg: torch.Tensor
    fr: torch.Tensor


class Accumulator:
    """One metric (or two sharing features) fed batch by batch."""

    def update(self, batch: Batch) -> None:
        raise NotImplementedError

    def result(self) -> dict[str, report.MetricSummary]:
        raise NotImplementedError

    def video_record(self, v: int) -> dict[str, object]:
        """Video ``v``'s own scores for the per-video records."""
        return {}


def batched(fn: Score, *tensors: torch.Tensor, size: int) -> torch.Tensor:
    """Apply ``fn`` over the first axis in chunks of ``size``; concatenates the (B, ...) outputs."""
    n = tensors[0].shape[0]
    return torch.cat([fn(*(t[i : i + size] for t in tensors)) for i in range(0, n, size)])


def pixel_score(name: str, lpips: torch.nn.Module | None, dev: torch.device) -> Score:
    """``name``'s (uint8 frames, uint8 frames) → per-frame float64 scores on the CPU."""
    if name == "lpips":
        return lambda x, y: (
            lpips(uint8_to_lpips_input(x.to(dev)), uint8_to_lpips_input(y.to(dev))).double().cpu()
        )
    fn = ssim_uint8 if name == "ssim" else psnr_uint8
    return lambda x, y: fn(x.to(dev), y.to(dev)).cpu()


class PerFrameScores(Accumulator):
    """LPIPS, SSIM or PSNR of every scored frame, kept per (video, frame)."""

    def __init__(
        self, name: str, score: Score, n: int, te: int, batch_frames: int, implementation: str
    ) -> None:
        self.name, self.score, self.batch_frames, self.implementation = (
            name,
            score,
            batch_frames,
            implementation,
        )
        self.values = np.zeros((n, te))

    def update(self, batch: Batch) -> None:
        scores = batched(self.score, batch.fg, batch.fr, size=self.batch_frames)
        self.values[batch.i : batch.j] = scores.reshape(batch.j - batch.i, -1).numpy()

    def result(self) -> dict[str, report.MetricSummary]:
        return {self.name: report.summarize_per_frame(self.name, self.values, self.implementation)}

    def video_record(self, v: int) -> dict[str, object]:
        return {self.name: float(self.values[v].mean()), f"{self.name}_per_frame": self.values[v].tolist()}


def stat_pairs(dim: int, count: int) -> StatPairs:
    return [(FeatureStats(dim), FeatureStats(dim)) for _ in range(count)]


def merge_all(parts: list[FeatureStats]) -> FeatureStats:
    out = parts[0]
    for p in parts[1:]:
        out = out.merge(p)
    return out


def _update_splits(stats: StatPairs, feats: list[torch.Tensor], split_of: np.ndarray) -> None:
    """Add each video's features (both sides) to the running sums of its split."""
    for s, pair in enumerate(stats):
        rows = torch.from_numpy(np.nonzero(split_of == s)[0])
        for side in (0, 1):
            pair[side].update(feats[side][rows].reshape(-1, pair[side].dim))


def _split_scores(stats: StatPairs, unbiased: bool) -> tuple[float, list[float], FeatureStats]:
    """The Fréchet distance over all splits, per split (when there are several), and the merged generated side."""
    total = merge_all([s for s, _ in stats]), merge_all([s for _, s in stats])
    split_vals = [frechet_from_stats(a, c, unbiased=unbiased) for a, c in stats] if len(stats) > 1 else []
    return frechet_from_stats(*total, unbiased=unbiased), split_vals, total[0]


class FIDStats(Accumulator):
    """Inception features of every scored frame in running sums per split, and per timestep when
    ``per_timestep`` (each pair holds two D×D float64 matrices: 64 MB at D = 2048)."""

    def __init__(
        self,
        embed: Score,
        dims: int,
        split_of: np.ndarray,
        splits: int,
        te: int,
        per_timestep: bool,
        batch_frames: int,
        implementation: str,
    ) -> None:
        self.embed, self.split_of, self.batch_frames, self.implementation = (
            embed,
            split_of,
            batch_frames,
            implementation,
        )
        self.splits = stat_pairs(dims, splits)
        self.per_t = stat_pairs(dims, te) if per_timestep else []

    def update(self, batch: Batch) -> None:
        b, te = batch.g.shape[:2]
        feats = [
            batched(self.embed, x, size=self.batch_frames).reshape(b, te, -1) for x in (batch.fg, batch.fr)
        ]
        _update_splits(self.splits, feats, self.split_of[batch.i : batch.j])
        for t, pair in enumerate(self.per_t):
            for side in (0, 1):
                pair[side].update(feats[side][:, t])

    def result(self) -> dict[str, report.MetricSummary]:
        total, split_vals, gen_total = _split_scores(self.splits, unbiased=True)
        summary = report.summarize_splits("fid", total, split_vals, gen_total.n, self.implementation)
        if self.per_t:
            curve = [frechet_from_stats(a, c, unbiased=True) if a.n >= 2 else None for a, c in self.per_t]
            summary.per_timestep = {"value": curve}
        return {"fid": summary}


class FVDStats(Accumulator):
    """FVD clip features: running sums per split (``fvd``) and each video's own distance (``fvd_pair``)."""

    def __init__(
        self,
        detector: Score,
        proto: FVDProtocol,
        metrics: tuple[str, ...],
        split_of: np.ndarray,
        splits: int,
        te: int,
        short_clips: str,
        batch_frames: int,
        implementations: dict[str, str],
    ) -> None:
        self.detector, self.proto, self.metrics, self.split_of, self.te = (
            detector,
            proto,
            metrics,
            split_of,
            te,
        )
        self.short_clips, self.batch_frames, self.implementations = short_clips, batch_frames, implementations
        self.splits = stat_pairs(FVD_DIM, splits)
        self.pair = np.zeros(len(split_of))

    def update(self, batch: Batch) -> None:
        clips = [select_clip(x, FVD_FRAMES, self.short_clips) for x in (batch.g, batch.r)]  # (b, 16, H, W, 3)
        feats = [batched(self.detector, c, size=max(1, self.batch_frames // 4)) for c in clips]  # (b, 400)
        self.pair[batch.i : batch.j] = (feats[0].double() - feats[1].double()).pow(2).sum(1).numpy()
        _update_splits(self.splits, feats, self.split_of[batch.i : batch.j])

    def result(self) -> dict[str, report.MetricSummary]:
        out = {}
        if "fvd" in self.metrics:
            out["fvd"] = self._fvd()
        if "fvd_pair" in self.metrics:
            out["fvd_pair"] = report.MetricSummary(
                name="fvd_pair",
                mean=float(self.pair.mean()),
                std=float(self.pair.std()),
                n=len(self.pair),
                std_over=report.STD_OVER["fvd_pair"],
                implementation=self.implementations["fvd_pair"],
            )
        return out

    def _fvd(self) -> report.MetricSummary:
        # The protocol's covariance: StyleGAN-V biased (1/N), VideoGPT unbiased (N − 1).
        total, split_vals, _ = _split_scores(self.splits, unbiased=self.proto.unbiased)
        summary = report.summarize_splits(
            "fvd", total, split_vals, len(self.pair), self.implementations["fvd"]
        )
        if self.te < FVD_FRAMES:
            summary.notes.append(f"clips padded from {self.te} to {FVD_FRAMES} frames (last frame repeated)")
        return summary

    def video_record(self, v: int) -> dict[str, object]:
        return {"fvd_pair": float(self.pair[v])} if "fvd_pair" in self.metrics else {}
