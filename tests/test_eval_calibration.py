"""Threshold rules: the quantile hits its rate, the bisection finds a monotone curve's boundary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crowdlens.eval.calibration import CalibrationPoint, CalibrationTarget, bisect, choose, quantile_threshold


def synthetic(threshold: float) -> CalibrationPoint:
    """A gated method whose CR rises and RT falls with the threshold (a logistic and a line)."""
    cr = 0.3 / (1.0 + math.exp(-(threshold - 5.0)))
    return CalibrationPoint(threshold=threshold, sr=1 - cr, cr=cr, rt=20.0 - threshold, fallback_share=1 - threshold / 10)


@pytest.mark.parametrize("share", [0.0, 0.05, 0.3, 0.9, 1.0])
def test_quantile_threshold_fires_on_its_share(share: float) -> None:
    scores = np.random.default_rng(0).normal(3.0, 2.0, 10_000)
    delta = quantile_threshold(scores, share)
    assert abs(float(np.mean(scores >= delta)) - share) <= 1e-3


def test_quantile_threshold_ignores_non_finite_scores_and_refuses_bad_shares() -> None:
    assert quantile_threshold(np.array([np.nan, 1.0, 2.0, 3.0, np.inf]), 1 / 3) == 3.0
    with pytest.raises(ValueError):
        quantile_threshold(np.array([1.0]), 1.5)
    with pytest.raises(ValueError):
        quantile_threshold(np.array([np.nan]), 0.5)


def test_bisection_finds_the_highest_safe_threshold() -> None:
    target = CalibrationTarget(kind="cr", value=0.05)
    points = bisect(synthetic, 0.0, 10.0, target, iterations=12)
    best = choose(points, target)
    exact = 5.0 - math.log(0.3 / 0.05 - 1.0)  # cr(t) = 0.05
    assert best is not None and best.cr <= 0.05 and abs(best.threshold - exact) < 10 / 2**12 * 2
    assert len(points) == 14


def test_bisection_finds_the_lowest_fast_threshold() -> None:
    target = CalibrationTarget(kind="rt", value=14.0)
    best = choose(bisect(synthetic, 0.0, 10.0, target, iterations=10), target)
    assert best is not None and best.rt <= 14.0 and abs(best.threshold - 6.0) < 0.02


def test_bisection_stops_when_an_end_decides() -> None:
    reachable = CalibrationTarget(kind="cr", value=0.5)  # even the highest threshold is safe enough
    points = bisect(synthetic, 0.0, 10.0, reachable, iterations=8)
    assert len(points) == 2 and choose(points, reachable) == points[1]
    unreachable = CalibrationTarget(kind="cr", value=0.0001)
    points = bisect(synthetic, 0.0, 10.0, unreachable, iterations=8)
    assert len(points) == 2 and choose(points, unreachable) is None


def test_targets_are_checked() -> None:
    with pytest.raises(ValueError):
        CalibrationTarget(kind="cr", value=1.5)
    with pytest.raises(ValueError):
        CalibrationTarget(kind="speed", value=1.0)  # type: ignore[arg-type]
    CalibrationTarget(kind="rt", value=15.0)
