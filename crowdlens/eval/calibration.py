"""Choosing a detector's threshold for a stated goal: pure functions over measured points.

A threshold t of a gated method (δ of ``cql-ldm`` and ``cql-ldm-filter``, the novelty threshold
of ``cql-esm-ne``) trades safety for time: the higher t, the rarer the fallback, so the
collision rate rises and the navigation time falls. ``crowdlens calibrate`` measures points
(t, SR, CR, RT, fallback share) on calibration episodes and picks t by one of three rules:

* ``cr``: the highest t whose CR is at most the target (the fastest run that is safe enough);
* ``rt``: the lowest t whose RT is at most the target (the safest run that is fast enough);
* ``fallback_share``: the (1 − q) quantile of the detector's score on held-out
  in-distribution states, so the detector fires on a share q of ordinary states.

The first two bisect on t, assuming the measured quantity is monotone in t; the choice is made
among every point measured, so a non-monotone step cannot hide a better one.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

TargetKind = Literal["cr", "rt", "fallback_share"]
TARGET_KINDS: tuple[str, ...] = typing.get_args(TargetKind)


@dataclass(frozen=True, kw_only=True, slots=True)
class CalibrationTarget:
    """What the threshold must achieve on the calibration episodes.

    Attributes:
        kind: ``cr`` (collision rate at most ``value``), ``rt`` (mean navigation time of the
            successful episodes at most ``value`` seconds) or ``fallback_share`` (the detector
            fires on a share ``value`` of held-out in-distribution states).
        value: the target (a rate in [0, 1], or seconds).
    """

    kind: TargetKind
    value: float

    def __post_init__(self) -> None:
        if self.kind not in TARGET_KINDS:
            raise ValueError(f"target kind must be one of {', '.join(TARGET_KINDS)}")
        if not math.isfinite(self.value) or self.value < 0:
            raise ValueError(f"the target must be a finite number ≥ 0, got {self.value}")
        if self.kind != "rt" and self.value > 1:
            raise ValueError(f"a {self.kind} target is a rate in [0, 1], got {self.value}")


@dataclass(frozen=True, kw_only=True, slots=True)
class CalibrationPoint:
    """One measured threshold: rates over the calibration episodes, RT in seconds (NaN: no success)."""

    threshold: float
    sr: float
    cr: float
    rt: float
    fallback_share: float
    """Share of decisions taken by the fallback."""


def meets(point: CalibrationPoint, target: CalibrationTarget) -> bool:
    """Whether a point satisfies a ``cr`` or ``rt`` target."""
    if target.kind == "cr":
        return point.cr <= target.value
    if target.kind == "rt":
        return math.isfinite(point.rt) and point.rt <= target.value
    raise ValueError("a fallback-share target is met by construction (quantile_threshold)")


def choose(points: list[CalibrationPoint], target: CalibrationTarget) -> CalibrationPoint | None:
    """The best point meeting the target: the highest threshold for ``cr``, the lowest for ``rt``; None if none does."""
    good = [p for p in points if meets(p, target)]
    if not good:
        return None
    pick = max if target.kind == "cr" else min
    return pick(good, key=lambda p: p.threshold)


def bisect(
    measure: Callable[[float], CalibrationPoint],
    low: float,
    high: float,
    target: CalibrationTarget,
    *,
    iterations: int,
) -> list[CalibrationPoint]:
    """Measure the ends of [low, high], then bisect toward the target's boundary.

    The ``cr`` boundary is the highest threshold that is still safe enough, the ``rt`` boundary
    the lowest that is fast enough; both assume the quantity is monotone in the threshold. When
    an end already decides the answer (the whole range meets the target, or none of it does) no
    bisection step is taken.

    ``measure`` may take the bisection variable to a threshold through any increasing map (a
    quantile of scores, say): the points carry the threshold it measured.

    Returns:
        Every measured point, in the order measured.
    """
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise ValueError(f"the threshold range must be finite with low < high, got [{low}, {high}]")
    points = [measure(low), measure(high)]
    low_ok, high_ok = meets(points[0], target), meets(points[1], target)
    # cr: safe at low, unsafe at high (else decided); rt: slow at low, fast at high (else decided).
    decided = (high_ok or not low_ok) if target.kind == "cr" else (low_ok or not high_ok)
    if decided:
        return points
    for _ in range(iterations):
        middle = 0.5 * (low + high)
        point = measure(middle)
        points.append(point)
        if meets(point, target) == (target.kind == "cr"):
            low = middle
        else:
            high = middle
    return points


def quantile_threshold(scores: NDArray[np.floating], share: float) -> float:
    """The (1 − share) quantile of ``scores``: a detector firing at score ≥ it fires on ≈ ``share`` of them.

    Raises:
        ValueError: no finite score, or a share outside [0, 1].
    """
    finite = np.asarray(scores, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        raise ValueError("no finite scores to take a quantile of")
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"the fallback share must be in [0, 1], got {share}")
    if share == 0.0:
        return float(np.nextafter(finite.max(), np.inf))  # fires on no state
    return float(np.quantile(finite, 1.0 - share, method="higher"))
