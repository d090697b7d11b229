"""95 % confidence intervals of the Table I metrics: Wilson for the rates, a seeded bootstrap for RT.

SR, TR and CR are binomial proportions over a run's episodes. The Wilson score interval
(E. B. Wilson, "Probable inference, the law of succession, and statistical inference", JASA 22,
1927) is

    (p̂ + z²/2n ± z·sqrt(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n),     z = 1.959964 for 95 %,

which, unlike the normal (Wald) interval, stays inside [0, 1] and keeps close to its nominal
coverage at rates near 0 or 1 (the collision rates here). RT is a mean over the successful
episodes only, with no closed form worth trusting for skewed times, so its interval is the
percentile bootstrap: :data:`BOOTSTRAP_RESAMPLES` resamples with replacement, drawn from a
generator seeded with :data:`BOOTSTRAP_SEED`, so the same episodes always give the same interval.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

Z_95 = 1.959963984540054
"""The standard normal's 97.5 % quantile."""
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
"""Seed of every bootstrap: the interval is a function of the values alone."""


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float | None, float | None]:
    """The Wilson score interval of a proportion ``successes / n``.

    Args:
        successes: episodes with the outcome.
        n: episodes.
        z: the normal quantile of the two-sided level (default 95 %).

    Returns:
        (low, high) in [0, 1]; (None, None) when ``n`` is 0.
    """
    if n <= 0:
        return None, None
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # Exact ends at 0 and n, where the formula gives them only up to rounding.
    low = 0.0 if successes <= 0 else max(0.0, centre - half)
    high = 1.0 if successes >= n else min(1.0, centre + half)
    return low, high


def bootstrap_mean_interval(
    values: ArrayLike, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED, level: float = 0.95
) -> tuple[float | None, float | None]:
    """The percentile bootstrap interval of a mean.

    Args:
        values: the sample (e.g. navigation times of the successful episodes, s).
        resamples: bootstrap resamples.
        seed: seed of the resampling generator.
        level: two-sided level.

    Returns:
        (low, high) in the values' unit; (None, None) for an empty sample. One value gives
        a zero-width interval.
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return None, None
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)  # (resamples,)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)
