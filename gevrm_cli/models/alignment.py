"""State alignment: prototype (SwAV-style) contrastive learning between current and goal states.

GEVRM paper §4.2, Eqs. 1–3: the current-state features ``f_ψ(x)`` and goal-state features
``f_ψ'(x_goal)`` are L2-normalised to ``z`` and ``ẑ``; both are scored against N trainable
L2-normalised prototypes ``E``; Sinkhorn-Knopp turns each batch of scores into equipartitioned
soft cluster assignments ``q``; and each side predicts the other's assignment (swapped
prediction). A (current, goal) pair from the same trajectory is the positive pair.

Details follow SwAV's ``main_swav.py`` (docs/bridge_policy.md §3.1, §3.4): prototypes re-normalised with
no grad at every training forward, temperature 0.1, ε 0.05, 3 Sinkhorn iterations, prototypes
frozen for the first iterations, and an optional FIFO queue of past embeddings that enlarges the
Sinkhorn batch (only the current rows are kept as targets).

Under DDP/FSDP the targets are those of the global batch, as SwAV's ``distributed_sinkhorn``: with
K = 3000 prototypes a per-rank batch of 32 can only spread its mass near uniformly (mean max q ≈ 0.01).
Each rank all-gathers the detached embeddings of every rank, runs Sinkhorn on [queue; all ranks'
rows] and keeps its own rows, so 2 ranks with batches a, b get exactly the targets one process gets
on the batch [a; b]. The queue holds gathered rows (identical on every rank, ``queue_length`` in
total = SwAV's ``queue_length`` summed over its per-rank queues).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn


@dataclass
class AlignmentConfig:
    """Prototype state alignment (GEVRM appendix table "SA Encoder settings")."""

    num_prototypes: int = 3000
    """N prototypes (SwAV and the GEVRM appendix: 3000)."""
    temperature: float = 0.1
    """δ in Eq. 2."""
    sinkhorn_eps: float = 0.05
    """ε of the Sinkhorn-Knopp targets (SwAV 0.05)."""
    sinkhorn_iters: int = 3
    """Sinkhorn-Knopp iterations (SwAV 3)."""
    freeze_prototypes_steps: int = 313
    """Training forwards during which the prototypes get no gradient (SwAV: one epoch, 313)."""
    queue_length: int = 0
    """Past embeddings per side kept for Sinkhorn (0 = no queue; SwAV small-batch recipe 3840)."""
    queue_start_step: int = 0
    """Use the queue only from this training forward on (SwAV starts it at epoch 15)."""
    gather: bool = True
    """Under torch.distributed, compute the Sinkhorn targets on the batch of all ranks (SwAV)."""

    def __post_init__(self) -> None:
        if self.num_prototypes < 2:
            raise ValueError(f"num_prototypes={self.num_prototypes}: need at least 2")
        if self.temperature <= 0 or self.sinkhorn_eps <= 0:
            raise ValueError(f"temperature={self.temperature}, sinkhorn_eps={self.sinkhorn_eps}: must be > 0")
        if self.sinkhorn_iters < 1:
            raise ValueError(f"sinkhorn_iters={self.sinkhorn_iters}: must be >= 1")
        if self.freeze_prototypes_steps < 0 or self.queue_length < 0 or self.queue_start_step < 0:
            raise ValueError("freeze_prototypes_steps, queue_length and queue_start_step must be >= 0")


@torch.no_grad()
def sinkhorn(scores: torch.Tensor, eps: float = 0.05, iters: int = 3) -> torch.Tensor:
    """Soft equipartitioned assignments (B, K) from prototype scores (B, K). Rows sum to 1.

    SwAV's ``distributed_sinkhorn`` in the log domain (numerically safe for any ε): alternately make
    every prototype (row of Q = K×B) carry mass 1/K and every sample (column) mass 1/B; finally
    scale columns to sum to 1. After the last iteration the per-sample marginal is exact and the
    per-prototype marginal is ≈ B/K.
    """
    b, k = scores.shape
    log_q = (scores.float() / eps).t()  # (K, B)
    log_q = log_q - torch.logsumexp(log_q.flatten(), dim=0)
    for _ in range(iters):
        log_q = log_q - torch.logsumexp(log_q, dim=1, keepdim=True) - math.log(k)  # rows → 1/K
        log_q = log_q - torch.logsumexp(log_q, dim=0, keepdim=True) - math.log(b)  # columns → 1/B
    return (log_q + math.log(b)).exp().t().to(scores.dtype)  # (B, K), columns of Q sum to 1


class StateAlignment(nn.Module):
    """Prototypes + swapped-prediction loss J_ψ (GEVRM paper, Eq. 3) on L2-normalised z, ẑ (B, D)."""

    def __init__(self, dim: int, config: AlignmentConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or AlignmentConfig()
        self.dim = dim
        self.prototypes = nn.Linear(dim, cfg.num_prototypes, bias=False)  # E, (K, D)
        with torch.no_grad():
            self.prototypes.weight.copy_(F.normalize(self.prototypes.weight, dim=1))
        # Counts training forwards, saved with the weights so freezing and the queue resume correctly.
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        if cfg.queue_length:
            self.register_buffer("queue", torch.zeros(2, cfg.queue_length, dim))
            self.register_buffer("queue_filled", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def normalize_prototypes(self) -> None:
        """SwAV step 1: ``E ← E / ‖E‖₂`` row-wise, in place, before the forward pass."""
        self.prototypes.weight.copy_(F.normalize(self.prototypes.weight, dim=1))

    def assign(self, z: torch.Tensor) -> torch.Tensor:
        """Hard cluster index (B,) of normalised embeddings: argmax over prototype scores."""
        w = F.normalize(self.prototypes.weight, dim=1)
        return (z @ w.t()).argmax(dim=1)

    def _gathered(self, z: torch.Tensor) -> tuple[torch.Tensor, int]:
        """(rows of every rank in rank order, offset of this rank's rows); (z, 0) outside DDP."""
        if not (self.config.gather and self.training and dist.is_available() and dist.is_initialized()):
            return z, 0
        world = dist.get_world_size()
        if world == 1:
            return z, 0
        z = z.detach().contiguous()
        n = torch.tensor([z.shape[0]], device=z.device)
        sizes = [torch.zeros_like(n) for _ in range(world)]
        dist.all_gather(sizes, n)
        counts = [int(c) for c in sizes]
        pad = z.new_zeros(
            (max(counts), z.shape[1])
        )  # all_gather needs equal shapes (last batch may be short)
        pad[: z.shape[0]] = z
        rows = [torch.empty_like(pad) for _ in range(world)]
        dist.all_gather(rows, pad)
        rank = dist.get_rank()
        return torch.cat([r[:c] for r, c in zip(rows, counts)]), sum(counts[:rank])

    @torch.no_grad()
    def _targets(self, side: int, z: torch.Tensor, use_queue: bool) -> tuple[torch.Tensor, int]:
        """Sinkhorn targets (B, K) of this rank's rows, computed on [queue; all ranks' rows]; rows seen."""
        cfg = self.config
        b = z.shape[0]
        w = self.prototypes.weight.detach()
        rows, offset = self._gathered(z.detach())
        past = self.queue[side, : int(self.queue_filled)] if use_queue else rows[:0]  # scored by current E
        q = sinkhorn(torch.cat([past, rows]) @ w.t(), cfg.sinkhorn_eps, cfg.sinkhorn_iters)
        q = q[past.shape[0] + offset : past.shape[0] + offset + b]
        if use_queue and self.training:  # FIFO: newest embeddings at the front
            keep = cfg.queue_length - min(rows.shape[0], cfg.queue_length)
            self.queue[side] = torch.cat([rows[: cfg.queue_length], self.queue[side, :keep]], dim=0)[
                : cfg.queue_length
            ]
        return q, rows.shape[0]

    def forward(self, z: torch.Tensor, z_hat: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """J_ψ = −E[q^source · ln p^target + q^target · ln p^source] (Eq. 3) and diagnostics.

        ``z`` (current) and ``z_hat`` (goal) must already be L2-normalised (Eq. 1). In training mode
        this re-normalises the prototypes first and, during the freeze period, keeps their gradient
        at zero (scores use a detached copy), as SwAV does.
        """
        cfg = self.config
        if z.shape != z_hat.shape or z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(
                f"expected z and z_hat of shape (B, {self.dim}), got {tuple(z.shape)}, {tuple(z_hat.shape)}"
            )
        if self.training:
            self.normalize_prototypes()
        w = self.prototypes.weight
        if self.training and cfg.freeze_prototypes_steps:
            # Frozen prototypes get an exact zero gradient (not None), which leaves Adam's update at 0
            # and keeps every parameter in the graph for DDP; no host sync needed for the test.
            frozen = self.num_updates < cfg.freeze_prototypes_steps
            w = torch.where(frozen, w.detach(), w)
        s_src = z @ w.t()  # (B, K) cosine similarities
        s_tgt = z_hat @ w.t()
        # The queue fills only once it is in use (SwAV creates it at epoch_queue_starts), so it never
        # feeds zeros to Sinkhorn.
        use_queue = cfg.queue_length > 0 and int(self.num_updates) >= cfg.queue_start_step
        q_src, n_rows = self._targets(0, z, use_queue)
        q_tgt, _ = self._targets(1, z_hat, use_queue)
        # Kept (detached) for diagnostics and the DDP test: the targets this rank trained against.
        self.last_targets = (q_src, q_tgt)
        if self.training and use_queue:
            self.queue_filled.fill_(min(int(self.queue_filled) + n_rows, cfg.queue_length))
        logp_src = F.log_softmax(s_src / cfg.temperature, dim=1)  # Eq. 2
        logp_tgt = F.log_softmax(s_tgt / cfg.temperature, dim=1)
        # Eq. 3 (the paper sums both directions; SwAV averages them with a factor 1/2).
        loss = -(q_src * logp_tgt).sum(1).mean() - (q_tgt * logp_src).sum(1).mean()
        if self.training:
            self.num_updates.add_(1)
        with torch.no_grad():
            agree = (s_src.argmax(1) == s_tgt.argmax(1)).float().mean()
            sharp = q_src.max(1).values.mean()  # 1/K: uniform targets that teach nothing
        return loss, {"sa_loss": loss.detach(), "sa_agreement": agree, "sa_target_max": sharp}


__all__ = ["AlignmentConfig", "StateAlignment", "sinkhorn"]
