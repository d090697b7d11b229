"""95 % intervals: Wilson for the rates, the seeded bootstrap for RT; coverage on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest

from crowdlens.eval.intervals import bootstrap_mean_interval, wilson_interval


def test_wilson_known_values_and_edges():
    # Wilson (1927) at 7 of 10: the textbook 95 % interval [0.397, 0.892].
    low, high = wilson_interval(7, 10)
    assert (round(low, 3), round(high, 3)) == (0.397, 0.892)
    assert wilson_interval(0, 10)[0] == 0.0 and 0 < wilson_interval(0, 10)[1] < 0.3  # never below 0, not degenerate
    assert wilson_interval(10, 10)[1] == 1.0
    assert wilson_interval(0, 0) == (None, None)


@pytest.mark.parametrize("p", [0.02, 0.2, 0.5, 0.8, 0.98])
def test_wilson_covers_a_bernoulli_rate_95_percent_of_the_time(p: float):
    # 2000 runs of 500 Bernoulli episodes each, from a fixed seed: the share of intervals that
    # contain p. The estimate's own noise is ±0.5 point (binomial over 2000 runs), well inside the tolerance.
    rng = np.random.default_rng(13)
    counts = rng.binomial(500, p, size=2000)
    covered = np.mean([lo <= p <= hi for lo, hi in (wilson_interval(int(c), 500) for c in counts)])
    assert 0.93 <= covered <= 0.975, covered


def test_bootstrap_interval_is_seeded_and_covers_the_mean():
    rng = np.random.default_rng(7)
    times = rng.exponential(12.0, size=40)
    assert bootstrap_mean_interval(times) == bootstrap_mean_interval(times)  # same values, same interval
    assert bootstrap_mean_interval(times) != bootstrap_mean_interval(times, seed=1)
    low, high = bootstrap_mean_interval(times)
    assert low < times.mean() < high
    assert bootstrap_mean_interval([]) == (None, None)
    assert bootstrap_mean_interval([13.0]) == (13.0, 13.0)
    # Coverage of the true mean (12 s) over 300 skewed samples of 50 successes: the percentile
    # bootstrap undercovers a little at this size, so the band is wider than Wilson's.
    samples = rng.exponential(12.0, size=(300, 50))
    covered = np.mean([lo <= 12.0 <= hi for lo, hi in (bootstrap_mean_interval(s, resamples=500) for s in samples)])
    assert 0.9 <= covered <= 0.98, covered
