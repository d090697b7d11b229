"""Pure geometry of moving discs: when two agents touch under constant velocities."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def dot2(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Dot products (…,) of 2-vectors (…, 2): x₀y₀ + x₁y₁.

    The same bits as ``np.sum(x * y, axis=-1)`` (a reduction over two terms adds them in this
    order), without a reduction's per-call overhead, which dominates on short last axes.
    """
    out: NDArray[np.float64] = x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1]
    return out


def time_to_collision(
    rel_position: NDArray[np.floating], rel_velocity: NDArray[np.floating], radius_sum: NDArray[np.floating] | float
) -> NDArray[np.float64]:
    """Time (s) until two discs first touch under constant velocities; +inf if never, 0 if they overlap now.

    Args:
        rel_position: (…, 2) other − own position (m).
        rel_velocity: (…, 2) other − own velocity (m/s).
        radius_sum: (…,) sum of the radii (m).
    """
    p, v = np.asarray(rel_position, dtype=np.float64), np.asarray(rel_velocity, dtype=np.float64)
    c = dot2(p, p) - np.asarray(radius_sum, dtype=np.float64) ** 2  # > 0: apart now
    b = dot2(p, v)  # < 0: closing
    a = dot2(v, v)
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hits = (c > 0) & (b < 0) & (disc >= 0) & (a > 0)
    return np.where(c <= 0, 0.0, np.where(hits, t, np.inf))
