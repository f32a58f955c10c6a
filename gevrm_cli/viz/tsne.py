"""t-SNE (van der Maaten & Hinton 2008): exact numpy for reference, exact torch and openTSNE for speed.

    xy = tsne(x, TSNEConfig(perplexity=30, seed=0))                 # "auto": torch, openTSNE from 3000
    xy = tsne(x, TSNEConfig(perplexity=30, seed=0, method="exact"))  # the numpy reference

Used for the GEVRM paper's Fig. "Comparison of state representations" (t-SNE of z and ẑ with and
without state alignment).

``method="exact"``: exact O(N²) gradients in numpy, the reference, for up to a few thousand points
(memory is a few N×N float64 matrices; 3000 points ≈ 0.3 GB). Follows the reference implementation:
per-point precision by binary search on the perplexity, symmetrised P, PCA initialisation scaled to
std 1e-4 (as scikit-learn), early exaggeration, momentum 0.5 → 0.8 and delta-bar-delta gains.

``method="torch"``: the same exact gradients, schedule and initialisation in torch, rearranged into
fewer passes over the N×N matrices (see :func:`_torch_exact`); the layout follows the numpy one to
float32 rounding. Fastest up to about 3000 points (O(N²) per step).

``method="bh"`` / ``"fft"``: openTSNE (Poličar et al. 2024) with the same perplexity, exaggeration,
iteration split, learning rate, momentum and PCA initialisation; P from approximate k = 3·perplexity
neighbours, repulsion by Barnes–Hut or by FFT-accelerated interpolation (FIt-SNE).

``"auto"``: numpy exact below 256 points (well under a second, and independent of thread counts),
torch below 3000, Barnes–Hut below 10 000 and FFT above (openTSNE's rule); torch up to
``MAX_POINTS`` if openTSNE is missing (the crossovers: bench/README.md §2.9).
tests/viz/test_viz_tsne.py checks that every method keeps the exact method's neighbourhoods;
bench/bench_tsne.py measures the speed-up.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from gevrm_cli.errors import ConfigError
from gevrm_cli.progress import Progress, ensure

log = logging.getLogger(__name__)

MAX_POINTS = 6000  # exact and torch methods: N×N matrices
METHODS = ("auto", "exact", "torch", "bh", "fft")
EXACT_BELOW = 256  # "auto" keeps the numpy reference for small sets: well under a second
TORCH_BELOW = 3000  # "auto": exact torch below, openTSNE above (crossover with Barnes–Hut near 3000)


@dataclass
class TSNEConfig:
    """t-SNE settings (defaults as in van der Maaten's reference code and scikit-learn)."""

    perplexity: float = 30.0
    """Effective number of neighbours; clamped to (N - 1) / 3 for small N."""
    n_iter: int = 1000
    """Gradient steps in total."""
    early_exaggeration: float = 12.0
    """P is multiplied by this for the first ``exaggeration_iters`` steps."""
    exaggeration_iters: int = 250
    """Length of the early-exaggeration phase."""
    learning_rate: float = 0.0
    """Step size; 0 means scikit-learn's 'auto': max(N / early_exaggeration / 4, 50)."""
    seed: int = 0
    """Seed of the tiny jitter added to the PCA initialisation (and of openTSNE's neighbour search)."""
    method: str = "auto"
    """exact (numpy, O(N²)), torch (exact, faster), bh (Barnes–Hut), fft (interpolation) or auto
    (see the module doc)."""
    n_jobs: int = 0
    """Threads for openTSNE and the torch method; 0 = all cores torch may use (on a machine shared with other
    jobs 1 can be faster: bench/README.md §2.9)."""

    def __post_init__(self) -> None:
        if self.perplexity <= 0:
            raise ConfigError("tsne.perplexity", self.perplexity, "must be > 0")
        if self.n_iter < 1:
            raise ConfigError("tsne.n_iter", self.n_iter, "must be >= 1")
        if self.early_exaggeration < 1:
            raise ConfigError("tsne.early_exaggeration", self.early_exaggeration, "must be >= 1")
        if self.learning_rate < 0:
            raise ConfigError("tsne.learning_rate", self.learning_rate, "must be >= 0 (0 = auto)")
        if self.method not in METHODS:
            raise ConfigError("tsne.method", self.method, f"must be one of {', '.join(METHODS)}")


def _sq_dists(x: np.ndarray) -> np.ndarray:
    s = (x * x).sum(1)
    d = s[:, None] + s[None, :] - 2.0 * (x @ x.T)
    np.maximum(d, 0.0, out=d)
    np.fill_diagonal(d, 0.0)
    return d


def _row_search(d: np.ndarray, perplexity: float, tol: float, max_steps: int) -> np.ndarray:
    """Binary search of each row's precision β_i so that the row's entropy is log(perplexity)."""
    n = d.shape[0]
    target = np.log(perplexity)
    d = d - d.min(1, keepdims=True)  # shift per row for numerical stability (cancels on normalising)
    beta = np.ones(n)
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    p = np.exp(-d)
    for _ in range(max_steps):  # vectorised over rows: each step halves every row's bracket
        p = np.exp(-d * beta[:, None])
        sp = np.maximum(p.sum(1), 1e-300)
        h = np.log(sp) + beta * (d * p).sum(1) / sp  # Shannon entropy (nats) of row i
        diff = h - target
        if np.all(np.abs(diff) < tol):
            break
        up = diff > 0  # entropy too high → sharpen (larger β)
        lo = np.where(up, beta, lo)
        hi = np.where(up, hi, beta)
        beta = np.where(
            up,
            np.where(np.isinf(hi), beta * 2.0, (beta + hi) / 2.0),
            np.where(np.isinf(lo), beta / 2.0, (beta + lo) / 2.0),
        )
    return p / np.maximum(p.sum(1, keepdims=True), 1e-300)


def conditional_probabilities(
    d2: np.ndarray, perplexity: float, tol: float = 1e-5, max_steps: int = 100
) -> np.ndarray:
    """Dense (N, N) rows p_{j|i} with entropy log(perplexity) (zero diagonal).

    Only the k = 3·perplexity nearest neighbours of each point get mass, as in scikit-learn's and
    openTSNE's affinities: beyond them exp(-β d²) is negligible, and the search costs O(N·k).
    """
    n = d2.shape[0]
    k = min(n - 1, int(3 * perplexity) + 1)
    d = d2.astype(np.float64, copy=True)
    np.fill_diagonal(d, np.inf)
    nbr = np.argpartition(d, k - 1, axis=1)[:, :k] if k < n - 1 else np.argsort(d, axis=1)[:, :k]
    rows = np.arange(n)[:, None]
    pk = _row_search(d[rows, nbr], perplexity, tol, max_steps)
    p = np.zeros((n, n))
    p[rows, nbr] = pk
    return p


def pca_init(x: np.ndarray, dims: int = 2) -> np.ndarray:
    """First ``dims`` principal components, scaled so component 0 has std 1e-4 (scikit-learn's init)."""
    xc = x - x.mean(0)
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    y = xc @ vt[:dims].T
    if y.shape[1] < dims:
        y = np.concatenate([y, np.zeros((len(y), dims - y.shape[1]))], axis=1)
    std = y[:, 0].std()
    return y / std * 1e-4 if std > 0 else y


def resolve_method(method: str, n: int) -> str:
    """The method ``auto`` stands for with ``n`` points (and whether openTSNE is installed)."""
    if method != "auto":
        return method
    if n < EXACT_BELOW:
        return "exact"
    if n < TORCH_BELOW:
        return "torch"
    try:
        import openTSNE  # noqa: F401
    except ImportError:
        log.info("t-SNE: openTSNE is not installed; using the exact method (torch)")
        return "torch"
    return "bh" if n < 10_000 else "fft"


def tsne(x: np.ndarray, cfg: TSNEConfig | None = None, progress: Progress | None = None) -> np.ndarray:
    """Embed (N, D) points into (N, 2) float32 with t-SNE (``cfg.method``)."""
    cfg = cfg or TSNEConfig()
    x = np.asarray(x, np.float64)
    if x.ndim != 2:
        raise ValueError(f"t-SNE expects (N, D) points, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("t-SNE input contains NaN or inf")
    n = len(x)
    method = resolve_method(cfg.method, n)
    if method in ("exact", "torch") and n > MAX_POINTS:
        raise ConfigError(
            "t-SNE points",
            n,
            f"{method} t-SNE is limited to {MAX_POINTS}; subsample (e.g. --max-points) or use --method bh (openTSNE)",
        )
    if n < 4:  # nothing to optimise: the PCA layout is as good as any
        return pca_init(x).astype(np.float32) * 1e4 if n > 1 else np.zeros((n, 2), np.float32)
    perplexity = min(cfg.perplexity, (n - 1) / 3.0)
    if perplexity < cfg.perplexity:
        log.info("t-SNE: perplexity %.1f lowered to %.1f for %d points", cfg.perplexity, perplexity, n)
    if method not in ("exact", "torch"):
        return _opentsne(x, cfg, perplexity, method, progress)
    p = joint_probabilities(x, perplexity)
    y = _initial_layout(x, cfg.seed)
    lr = cfg.learning_rate or max(n / cfg.early_exaggeration / 4.0, 50.0)
    if method == "torch":
        return _torch_exact(p, y, cfg, lr, progress)
    p32 = p.astype(np.float32)
    update = np.zeros_like(y)
    gains = np.ones_like(y)
    num = np.empty((n, n), np.float32)
    w = np.empty((n, n), np.float32)
    for exag, momentum in _schedule(cfg, progress, f"t-SNE of {n} points"):
        # Student-t kernel num_ij = (1 + |y_i − y_j|²)⁻¹, in place to keep to two N×N buffers.
        sq = (y * y).sum(1)
        np.matmul(y, y.T, out=num)
        num *= -2.0
        num += sq[:, None]
        num += sq[None, :]
        np.maximum(num, 0.0, out=num)
        num += 1.0
        np.reciprocal(num, out=num)
        np.fill_diagonal(num, 0.0)
        # w = (exag·p − q) ⊙ num with q = num / Σ num
        np.multiply(num, -1.0 / num.sum(), out=w)
        w += p32 if exag == 1.0 else exag * p32
        w *= num
        grad = 4.0 * (w.sum(1)[:, None] * y - w @ y)  # dC/dy_i = 4 Σ_j (p_ij − q_ij) num_ij (y_i − y_j)
        same = np.sign(grad) == np.sign(update)
        gains = np.where(same, gains * 0.8, gains + 0.2).astype(np.float32)
        np.maximum(gains, 0.01, out=gains)
        update = (momentum * update - lr * gains * grad).astype(np.float32)
        y = y + update
        y -= y.mean(0)
    return y.astype(np.float32)


def _schedule(cfg: TSNEConfig, progress: Progress | None, label: str) -> Iterator[tuple[float, float]]:
    """(exaggeration, momentum) of each step, advancing the progress bar every 50 steps."""
    bar = ensure(progress)
    bar.start(cfg.n_iter, label)
    for it in range(cfg.n_iter):
        early = it < cfg.exaggeration_iters
        yield (cfg.early_exaggeration if early else 1.0), (0.5 if early else 0.8)
        if (it + 1) % 50 == 0 or it + 1 == cfg.n_iter:
            bar.advance(50 if (it + 1) % 50 == 0 else (it + 1) % 50)


def joint_probabilities(x: np.ndarray, perplexity: float) -> np.ndarray:
    """Symmetric joint P (t-SNE paper, §3) as a dense (N, N) float64 matrix, floored at 1e-12."""
    n = len(x)
    p = conditional_probabilities(_sq_dists(x), perplexity)
    p = (p + p.T) / (2.0 * n)
    np.maximum(p, 1e-12, out=p)
    return p


def _initial_layout(x: np.ndarray, seed: int, dtype: type = np.float32) -> np.ndarray:
    """PCA initialisation plus a seeded 1e-6 jitter (every method starts from it)."""
    rng = np.random.default_rng(seed)
    return (pca_init(x) + rng.normal(scale=1e-6, size=(len(x), 2))).astype(dtype)


def _torch_exact(
    p: np.ndarray, y0: np.ndarray, cfg: TSNEConfig, lr: float, progress: Progress | None
) -> np.ndarray:
    """The exact method's iterations in torch: the same gradients and schedule in fewer N×N passes.

    Why it is faster than the numpy loop (per-step times: bench/README.md §2.9):
    * 1 + |y_i − y_j|² comes out of one matmul of (N, 4) factors [y, |y|², 1]·[−2y, 1, |y|² + 1]ᵀ;
    * exag·p⊙num − num²/Z = exag·num⊙(p − num/(exag·Z)): two in-place passes and one product;
    * the matrix is symmetric, so the row sums and Σ_j w_ij y_j are one (3, N)·(N, N) product,
      which BLAS runs faster than (N, N)·(N, 3);
    * every elementwise pass runs on torch's threads.
    """
    import torch

    n = len(y0)
    threads = torch.get_num_threads()
    if cfg.n_jobs:
        torch.set_num_threads(cfg.n_jobs)
    try:
        with torch.no_grad():
            pt = torch.from_numpy(p.astype(np.float32))
            y = torch.from_numpy(y0.copy())
            num = torch.empty(n, n)
            w = torch.empty(n, n)
            left = torch.ones(n, 4)  # [y, |y|², 1]
            right = torch.ones(n, 4)  # [−2y, 1, |y|² + 1]
            ya = torch.ones(3, n)  # [yᵀ; 1]
            diag = num.diagonal()
            update = torch.zeros_like(y)
            gains = torch.ones_like(y)
            for exag, momentum in _schedule(cfg, progress, f"t-SNE of {n} points (torch)"):
                sq = (y * y).sum(1)
                left[:, :2] = y
                left[:, 2] = sq
                torch.mul(y, -2.0, out=right[:, :2])
                torch.add(sq, 1.0, out=right[:, 3])
                torch.mm(left, right.T, out=num)  # no clamp at 1: rounding only, for coincident points
                num.reciprocal_()
                diag.zero_()
                z = float(num.sum())
                torch.add(pt, num, alpha=-1.0 / (exag * z), out=w)
                w.mul_(num)
                ya[:2] = y.T
                s = torch.mm(ya, w)  # rows: Σ_j w_ij y_j (x, y) and Σ_j w_ij, by symmetry of w
                grad = (s[2:].T * y - s[:2].T).mul_(4.0 * exag)
                same = torch.sign(grad) == torch.sign(update)
                gains = torch.where(same, gains * 0.8, gains + 0.2).clamp_(min=0.01)
                update.mul_(momentum).addcmul_(gains, grad, value=-lr)
                y = y + update
                y -= y.mean(0)
            return y.numpy().astype(np.float32)
    finally:
        torch.set_num_threads(threads)


def _opentsne(
    x: np.ndarray, cfg: TSNEConfig, perplexity: float, method: str, progress: Progress | None
) -> np.ndarray:
    from gevrm_cli.errors import require_package

    otsne = require_package("openTSNE", "openTSNE")
    n = len(x)
    # openTSNE's gradient lacks the exact method's factor 4, so the same step is 4·lr; "auto" is
    # openTSNE's N / exaggeration per phase (Belkina et al. 2019), which converges faster at large N.
    lr: float | str = 4.0 * cfg.learning_rate if cfg.learning_rate else "auto"
    jobs = cfg.n_jobs or _threads()
    bar = ensure(progress)
    bar.start(cfg.n_iter, f"t-SNE of {n} points ({method})")

    def tick(iteration: int, error: float, embedding: object) -> bool:
        bar.advance(50)
        return False  # never stop early: the same number of steps as the exact method

    ee = min(cfg.exaggeration_iters, cfg.n_iter)
    init = _initial_layout(x, cfg.seed, np.float64)
    # Same schedule as the exact method: exaggerated phase with momentum 0.5, then 0.8.
    # Exact neighbours in the Barnes–Hut range: faster than Annoy there (openTSNE's "auto" picks it
    # from 1000 points on) and no approximation (bench/README.md §2.9).
    affinities = otsne.affinity.PerplexityBasedNN(
        x,
        perplexity=perplexity,
        method="exact" if method == "bh" else "auto",
        n_jobs=jobs,
        random_state=cfg.seed,
        verbose=False,
    )
    emb = otsne.TSNEEmbedding(
        init,
        affinities,
        negative_gradient_method=method,
        learning_rate=lr,
        n_jobs=jobs,
        random_state=cfg.seed,
        callbacks=tick,
        callbacks_every_iters=50,
        verbose=False,
    )
    emb = emb.optimize(n_iter=ee, exaggeration=cfg.early_exaggeration, momentum=0.5)
    if cfg.n_iter > ee:
        emb = emb.optimize(n_iter=cfg.n_iter - ee, exaggeration=1.0, momentum=0.8)
    return np.asarray(emb, dtype=np.float32)


def _threads() -> int:
    try:
        import torch

        return max(1, int(torch.get_num_threads()))
    except ImportError:  # pragma: no cover - torch is a dependency
        import os

        return max(1, os.cpu_count() or 1)


def kl_divergence(x: np.ndarray, y: np.ndarray, perplexity: float = 30.0) -> float:
    """KL(P‖Q) of a layout ``y`` for points ``x`` (lower is a more faithful embedding)."""
    n = len(x)
    p = conditional_probabilities(_sq_dists(np.asarray(x, np.float64)), min(perplexity, (n - 1) / 3.0))
    p = np.maximum((p + p.T) / (2.0 * n), 1e-12)
    num = 1.0 / (1.0 + _sq_dists(np.asarray(y, np.float64)))
    np.fill_diagonal(num, 0.0)
    q = np.maximum(num / num.sum(), 1e-12)
    off = ~np.eye(n, dtype=bool)
    return float((p[off] * np.log(p[off] / q[off])).sum())


__all__ = [
    "MAX_POINTS",
    "METHODS",
    "TSNEConfig",
    "conditional_probabilities",
    "kl_divergence",
    "pca_init",
    "resolve_method",
    "tsne",
]
