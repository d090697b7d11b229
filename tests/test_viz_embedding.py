"""The Table III latent map: scikit-learn's t-SNE, seeded and reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from crowdlens.viz.embedding import tsne_map


def clusters(rng: np.random.Generator, per: int = 30) -> tuple[np.ndarray, np.ndarray]:
    centres = np.array([[0.0] * 8, [6.0] * 8, [-6.0, 6.0] * 4])
    labels = np.repeat(np.arange(3), per)
    return centres[labels] + rng.normal(size=(3 * per, 8)), labels


def test_same_seed_same_map_and_clusters_stay_apart():
    x, labels = clusters(np.random.default_rng(2))
    a = tsne_map(x, seed=5)
    assert a.shape == (90, 2) and np.array_equal(a, tsne_map(x, seed=5))
    centres = np.stack([a[labels == c].mean(axis=0) for c in range(3)])
    nearest = np.argmin(((a[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
    assert (nearest == labels).mean() >= 0.95


def test_small_and_bad_inputs():
    assert tsne_map(np.array([[0.0, 1.0], [1.0, 0.0], [2.0, 2.0], [3.0, 1.0]]), seed=0).shape == (4, 2)  # perplexity clamped
    with pytest.raises(ValueError, match="N ≥ 2"):
        tsne_map(np.zeros((1, 3)), seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        tsne_map(np.array([[0.0, np.nan], [1.0, 2.0]]), seed=0)
