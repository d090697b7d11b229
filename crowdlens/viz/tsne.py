"""Exact t-SNE in numpy: 2-D maps of policy latents (the paper's Table III latent-space panel).

L. van der Maaten and G. Hinton, "Visualizing Data using t-SNE", JMLR 9, 2008. With input
points x_i, the conditional affinities are Gaussian, p_{j|i} ∝ exp(−β_i ‖x_i − x_j‖²), with a
per-point precision β_i found by bisection so that the entropy of P_i equals log(perplexity)
(nats). They are symmetrized, p_ij = (p_{j|i} + p_{i|j}) / 2N. The map points y_i have Student-t
affinities q_ij = (1 + ‖y_i − y_j‖²)⁻¹ / Z with Z = Σ_{k≠l} (1 + ‖y_k − y_l‖²)⁻¹, and gradient
descent minimises KL(P ‖ Q):

    ∂KL/∂y_i = 4 Σ_j (p_ij − q_ij) (1 + ‖y_i − y_j‖²)⁻¹ (y_i − y_j)

with early exaggeration (P × α for the first iterations), momentum, and per-coordinate gains
(+0.2 when the gradient flips sign against the last update, ×0.8 otherwise; Jacobs 1988). The
learning rate defaults to max(N / α / 4, 50) (Belkina et al., 2019).

The cost is O(N²) per iteration. The gradient is computed in row blocks that stay in cache, and
because q_ij (1 + d_ij)⁻¹ = (1 + d_ij)⁻² / Z, the blocks need no second pass once Z is known.
Input distances and entropies are float64; the exponentials and the optimisation are float32.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True, slots=True)
class TSNEConfig:
    """Settings of :func:`tsne` (defaults follow van der Maaten & Hinton and scikit-learn)."""

    perplexity: float = 30.0
    """Effective number of neighbours; clamped to (N − 1) / 3 for small inputs."""
    n_iter: int = 750
    """Gradient steps in total, the exaggerated ones included."""
    exaggeration_iter: int = 250
    """Steps with exaggerated P (and momentum ``momentum_early``)."""
    early_exaggeration: float = 12.0
    """α: the factor on P during the first ``exaggeration_iter`` steps."""
    learning_rate: float | None = None
    """Step size; None for max(N / α / 4, 50)."""
    momentum_early: float = 0.5
    momentum_late: float = 0.8
    min_gain: float = 0.01
    init: Literal["pca", "random"] = "pca"
    """``pca``: the first two principal components; ``random``: N(0, 1e-4²) from the seed."""
    block_elements: int = 100_000
    """Size of the blocks of the N × N kernel processed at once: rows = block_elements // N.

    Small blocks stay in cache and keep every BLAS call below OpenBLAS's multi-threading
    threshold; threaded calls this thin were 4–10× slower on a busy 2-core machine.
    """

    def __post_init__(self) -> None:
        if self.perplexity <= 0:
            raise ValueError("perplexity must be positive")
        if not 0 <= self.exaggeration_iter <= self.n_iter:
            raise ValueError("exaggeration_iter must lie in [0, n_iter]")
        if self.init not in ("pca", "random"):
            raise ValueError("init must be pca or random")
        if self.block_elements < 1:
            raise ValueError("block_elements must be at least 1")


def _squared_distances(x: NDArray[np.float64]) -> NDArray[np.float64]:
    sq = np.einsum("ij,ij->i", x, x)
    d: NDArray[np.float64] = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)
    np.maximum(d, 0.0, out=d)  # cancellation can leave tiny negatives
    np.fill_diagonal(d, 0.0)
    return d


def conditional_affinities(
    sq_dist: NDArray[np.float64], perplexity: float, *, tol: float = 1e-5, max_steps: int = 100
) -> NDArray[np.float64]:
    """Row-stochastic p_{j|i} whose rows have entropy log(perplexity) (nats).

    Each row's precision β_i is found by bisection (doubling / halving until bracketed); all
    rows are searched together, and converged rows drop out. The exponentials are float32
    (5× faster than float64 here); the entropy is accumulated in float64.

    Args:
        sq_dist: (N, N) squared input distances.
        perplexity: target perplexity, 1 < perplexity < N.
        tol: tolerance on the entropy (nats).
        max_steps: bisection steps at most.

    Returns:
        (N, N) conditional affinities, zero diagonal, rows summing to 1.
    """
    n = sq_dist.shape[0]
    target = math.log(perplexity)
    # The entropy is unchanged by shifting a row's distances, so shift by the nearest neighbour's
    # distance: exp() then never underflows to an all-zero row.
    d = sq_dist.copy()
    np.fill_diagonal(d, np.inf)
    d -= d.min(axis=1, keepdims=True)
    np.fill_diagonal(d, 0.0)  # finite, so 0 · d stays 0; the self term is zeroed after exp()
    d32 = d.astype(np.float32)
    del d
    beta = np.ones(n)
    lo = np.zeros(n)
    hi = np.full(n, np.inf)
    p = np.zeros((n, n), dtype=np.float32)
    active = np.arange(n)
    for _ in range(max_steps):
        rows = d32[active]  # (A, N)
        e = np.exp(rows * (-beta[active]).astype(np.float32)[:, None])
        e[np.arange(active.size), active] = 0.0
        total = e.sum(axis=1, dtype=np.float64)
        spread = np.einsum("ij,ij->i", rows, e, dtype=np.float64)
        entropy = np.log(total) + beta[active] * spread / total
        p[active] = e / total.astype(np.float32)[:, None]
        diff = entropy - target
        done = np.abs(diff) <= tol
        too_flat = diff > 0  # entropy too high: sharpen (raise β)
        b = beta[active]
        lo[active] = np.where(too_flat, b, lo[active])
        hi[active] = np.where(too_flat, hi[active], b)
        new_beta = np.where(np.isinf(hi[active]), b * 2.0, np.where(too_flat, (b + hi[active]) / 2.0, (b + lo[active]) / 2.0))
        beta[active] = np.where(done, b, new_beta)
        active = active[~done]
        if active.size == 0:
            break
    if active.size:
        logger.debug("perplexity search: %d of %d rows unconverged after %d steps", active.size, n, max_steps)
    np.fill_diagonal(p, 0.0)
    return p.astype(np.float64)


def joint_affinities(x: ArrayLike, perplexity: float) -> NDArray[np.float64]:
    """Symmetrized p_ij = (p_{j|i} + p_{i|j}) / 2N of points ``x`` (N, D), floored at 1e-12."""
    points = np.asarray(x, dtype=np.float64)
    cond = conditional_affinities(_squared_distances(points), perplexity)
    p: NDArray[np.float64] = (cond + cond.T) / (2.0 * points.shape[0])
    np.maximum(p, 1e-12, out=p)
    np.fill_diagonal(p, 0.0)
    return p


def _initial_map(x: NDArray[np.float64], cfg: TSNEConfig, rng: np.random.Generator) -> NDArray[np.float32]:
    n = x.shape[0]
    if cfg.init == "random" or n < 3:
        return (1e-4 * rng.standard_normal((n, 2))).astype(np.float32)
    centred = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    components = vt[:2]
    # SVD signs are arbitrary; fix them so the map does not mirror between LAPACK builds.
    signs = np.sign(components[np.arange(components.shape[0]), np.abs(components).argmax(axis=1)])
    y = centred @ (components * signs[:, None]).T
    if y.shape[1] < 2:
        y = np.hstack([y, np.zeros((n, 2 - y.shape[1]))])
    scale = y[:, 0].std()
    return (1e-4 * y / scale if scale > 0 else 1e-4 * rng.standard_normal((n, 2))).astype(np.float32)


def _gradient(p: NDArray[np.float32], y: NDArray[np.float32], exaggeration: float, block_rows: int) -> NDArray[np.float32]:
    """∂KL/∂y (N, 2) for affinities P × exaggeration."""
    n = y.shape[0]
    sq = np.einsum("ij,ij->i", y, y)
    ones = np.ones((n, 1), dtype=np.float32)
    # 1 + ‖y_i − y_j‖² = [y_i, 1, ‖y_i‖² + 1] · [−2 y_j, ‖y_j‖², 1]: one (B, 4) @ (4, N) product
    # per block instead of a product and three broadcast passes.
    left = np.hstack([y, ones, (sq + 1.0)[:, None]])  # (N, 4)
    right = np.ascontiguousarray(np.hstack([-2.0 * y, sq[:, None], ones]).T)  # (4, N)
    y1 = np.hstack([y, ones])  # (N, 3): c @ y1 gives Σ_j c_ij y_j and Σ_j c_ij at once
    attract = np.empty((n, 3), dtype=np.float32)  # [Σ_j p_ij w_ij y_j, Σ_j p_ij w_ij], w = (1 + d)⁻¹
    repulse = np.empty((n, 3), dtype=np.float32)  # the same with w_ij², divided by Z below
    z = 0.0
    for start in range(0, n, block_rows):
        stop = min(start + block_rows, n)
        # The expansion cancels in float32 with an error ≈ 1e-7 · ‖y‖²; the map is centred and spans
        # tens to hundreds of units, so 1 + d ≥ 1 − 0.01 off the diagonal. (Clamping cost a fifth of the time.)
        w = left[start:stop] @ right  # (B, N)
        w[np.arange(stop - start), np.arange(start, stop)] = np.inf  # no self-affinity: 1 / inf = 0
        np.reciprocal(w, out=w)
        z += float(w.sum())  # numpy's pairwise float32 sum; accumulated over blocks in float64
        a = p[start:stop] * w
        attract[start:stop] = a @ y1
        w *= w
        repulse[start:stop] = w @ y1
    # Σ_j c_ij (y_i − y_j) = y_i Σ_j c_ij − Σ_j c_ij y_j
    attract_force = attract[:, 2:3] * y - attract[:, :2]
    repulse_force = repulse[:, 2:3] * y - repulse[:, :2]
    return np.float32(4.0) * (np.float32(exaggeration) * attract_force - repulse_force / np.float32(z))


def kl_divergence(p: NDArray[np.floating], y: NDArray[np.floating]) -> float:
    """KL(P ‖ Q) of a map ``y`` (N, 2) for joint affinities ``p`` (N, N), in nats."""
    d = _squared_distances(np.asarray(y, dtype=np.float64))
    w = 1.0 / (1.0 + d)
    np.fill_diagonal(w, 0.0)
    q = np.maximum(w / w.sum(), 1e-12)
    pp = np.asarray(p, dtype=np.float64)
    mask = pp > 0
    return float(np.sum(pp[mask] * np.log(pp[mask] / q[mask])))


def tsne(x: ArrayLike, *, seed: int, cfg: TSNEConfig | None = None) -> NDArray[np.float64]:
    """Embed the rows of ``x`` in 2-D with exact t-SNE (see the module docstring).

    Deterministic for a given seed on a given machine (another BLAS build may change the last
    bits). 2,500 points of 56 dimensions take ≈ 12.5 s, 1.1 s of it for the affinities (measured
    on one core of the project's 2-core machine; the blocks keep BLAS single-threaded).

    Args:
        x: (N, D) points, N ≥ 2.
        seed: seeds ``np.random.default_rng`` (random init; PCA init uses it only as a fallback).
        cfg: settings; ``TSNEConfig()`` when None.

    Returns:
        (N, 2) map coordinates, centred on the origin.

    Raises:
        ValueError: fewer than 2 points or non-finite values.
    """
    cfg = cfg or TSNEConfig()
    points = np.asarray(x, dtype=np.float64)
    if points.ndim != 2 or points.shape[0] < 2:
        raise ValueError(f"t-SNE needs an (N ≥ 2, D) array, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("t-SNE input contains NaN or inf")
    n = points.shape[0]
    rng = np.random.default_rng(seed)
    perplexity = min(cfg.perplexity, max((n - 1) / 3.0, 1.0 + 1e-3))
    p = joint_affinities(points, perplexity).astype(np.float32)
    y = _initial_map(points, cfg, rng)
    lr = np.float32(cfg.learning_rate if cfg.learning_rate is not None else max(n / cfg.early_exaggeration / 4.0, 50.0))
    block_rows = max(1, cfg.block_elements // n)
    update = np.zeros_like(y)
    gains = np.ones_like(y)
    for it in range(cfg.n_iter):
        early = it < cfg.exaggeration_iter
        grad = _gradient(p, y, cfg.early_exaggeration if early else 1.0, block_rows)
        flipped = np.sign(grad) == np.sign(update)  # the gradient points against the last step
        gains = np.where(flipped, gains * np.float32(0.8), gains + np.float32(0.2))
        np.maximum(gains, np.float32(cfg.min_gain), out=gains)
        momentum = np.float32(cfg.momentum_early if early else cfg.momentum_late)
        update = momentum * update - lr * gains * grad
        y = y + update
        y -= y.mean(axis=0)
    if logger.isEnabledFor(logging.DEBUG):
        logger.debug("t-SNE of %d points: KL %.4f nats", n, kl_divergence(p, y))
    return y.astype(np.float64)
