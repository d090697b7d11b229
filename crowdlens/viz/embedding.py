"""2-D maps of policy latents (the paper's Table III latent panel) with scikit-learn's t-SNE.

L. van der Maaten and G. Hinton, "Visualizing Data using t-SNE", JMLR 9, 2008, as implemented
by ``sklearn.manifold.TSNE`` (Barnes–Hut gradient, PCA initialisation, learning rate
max(N / early_exaggeration / 4, 50)), on one thread. Seeded through ``random_state``, so the
same latents and seed give the same map, bit for bit, on one machine.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

PERPLEXITY = 30.0
"""Effective number of neighbours; clamped to (N − 1) / 3 for small inputs (t-SNE needs perplexity < N)."""


def tsne_map(latents: ArrayLike, *, seed: int, perplexity: float = PERPLEXITY) -> NDArray[np.float64]:
    """The (N, 2) t-SNE embedding of (N, D) latents.

    Args:
        latents: the points, one row each (any units; distances are Euclidean).
        seed: ``random_state`` of the embedding.
        perplexity: see :data:`PERPLEXITY`.

    Raises:
        ValueError: fewer than 2 points, or non-finite values.
    """
    from sklearn.manifold import TSNE  # scikit-learn (and scipy) only when a map is drawn
    from threadpoolctl import threadpool_limits

    x = np.asarray(latents, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"t-SNE needs an (N, D) array with N ≥ 2, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("t-SNE input has non-finite values")
    effective = min(perplexity, max((x.shape[0] - 1) / 3.0, 1.0))
    tsne = TSNE(n_components=2, perplexity=effective, init="pca", learning_rate="auto", random_state=seed)
    # One thread: the Barnes–Hut gradient sums in a fixed order (the same map whatever the core
    # count), and OpenMP threads on busy cores were 4x slower (11 s vs 47 s for 2000 latents on 2 cores).
    with threadpool_limits(limits=1):
        embedding: NDArray[np.float64] = np.asarray(tsne.fit_transform(x), dtype=np.float64)
    return embedding
