"""Exact t-SNE: perplexity calibration, the gradient against finite differences, clusters, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from crowdlens.viz import tsne as t


def clusters(rng: np.random.Generator, per: int = 50, dim: int = 10) -> tuple[np.ndarray, np.ndarray]:
    centres = np.eye(3, dim) * 12.0
    x = np.concatenate([c + rng.normal(0, 1, (per, dim)) for c in centres])
    return x, np.repeat(np.arange(3), per)


def knn_agreement(y: np.ndarray, labels: np.ndarray, k: int = 5) -> float:
    d = ((y[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    neighbours = np.argsort(d, axis=1)[:, :k]
    return float((labels[neighbours] == labels[:, None]).mean())


def test_rows_reach_the_target_perplexity():
    rng = np.random.default_rng(0)
    x, _ = clusters(rng, per=40)
    p = t.conditional_affinities(t._squared_distances(x), 20.0)
    assert np.allclose(p.sum(axis=1), 1.0)
    assert np.all(np.diag(p) == 0)
    entropy = -np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0), axis=1)
    assert np.allclose(np.exp(entropy), 20.0, rtol=1e-3)
    joint = t.joint_affinities(x, 20.0)
    assert np.allclose(joint, joint.T) and joint.sum() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("block_rows", [1, 7, 64])
def test_gradient_matches_finite_differences_of_kl(block_rows: int):
    rng = np.random.default_rng(1)
    n = 24
    p = t.joint_affinities(rng.normal(0, 1, (n, 5)), 5.0)
    y = rng.normal(0, 1, (n, 2))
    grad = t._gradient(p.astype(np.float32), y.astype(np.float32), 1.0, block_rows)
    eps = 1e-5
    numeric = np.zeros_like(y)
    for i in range(n):
        for j in range(2):
            step = np.zeros_like(y)
            step[i, j] = eps
            numeric[i, j] = (t.kl_divergence(p, y + step) - t.kl_divergence(p, y - step)) / (2 * eps)
    assert np.allclose(grad, numeric, atol=2e-4 * np.abs(numeric).max())


def test_clusters_stay_apart():
    x, labels = clusters(np.random.default_rng(2))
    y = t.tsne(x, seed=0)
    assert y.shape == (150, 2) and np.isfinite(y).all()
    assert knn_agreement(y, labels) >= 0.95
    # Every point's nearest cluster centre in the map is its own cluster's.
    centres = np.stack([y[labels == c].mean(axis=0) for c in range(3)])
    nearest = np.argmin(((y[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
    assert (nearest == labels).mean() >= 0.95


def test_same_seed_same_embedding_and_the_seed_matters():
    x, _ = clusters(np.random.default_rng(3), per=20)
    cfg = t.TSNEConfig(init="random", n_iter=300, exaggeration_iter=100)
    a = t.tsne(x, seed=5, cfg=cfg)
    assert np.array_equal(a, t.tsne(x, seed=5, cfg=cfg))
    assert not np.allclose(a, t.tsne(x, seed=6, cfg=cfg))
    pca = t.TSNEConfig(n_iter=300, exaggeration_iter=100)
    assert np.array_equal(t.tsne(x, seed=0, cfg=pca), t.tsne(x, seed=0, cfg=pca))


def test_optimisation_lowers_the_kl_divergence():
    x, _ = clusters(np.random.default_rng(4), per=20)
    p = t.joint_affinities(x, 15.0)
    start = t.tsne(x, seed=0, cfg=t.TSNEConfig(perplexity=15.0, n_iter=1, exaggeration_iter=0))
    end = t.tsne(x, seed=0, cfg=t.TSNEConfig(perplexity=15.0))
    assert t.kl_divergence(p, end) < 0.5 * t.kl_divergence(p, start)


def test_small_and_bad_inputs():
    assert t.tsne(np.array([[0.0, 1.0], [1.0, 0.0], [2.0, 2.0]]), seed=0).shape == (3, 2)  # perplexity clamped
    with pytest.raises(ValueError):
        t.tsne(np.zeros((1, 3)), seed=0)
    with pytest.raises(ValueError):
        t.tsne(np.array([[0.0, np.nan], [1.0, 2.0]]), seed=0)
    with pytest.raises(ValueError):
        t.TSNEConfig(exaggeration_iter=10, n_iter=5)
