"""The 81 discrete holonomic actions of the paper's eq. 4, in CrowdNav's order.

Index 0 is stop; then for each heading jπ/8 (j = 0..15, world frame) the five speeds
(e^{(i+1)/5} − 1)/(e − 1)·v_pref, i = 0..4 (rotation-major, speed-minor), as CrowdNav's
``build_action_space`` enumerates them.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

N_ACTIONS = 81
N_SPEEDS = 5
N_HEADINGS = 16

SPEED_FRACTIONS: NDArray[np.float64] = (np.exp((np.arange(N_SPEEDS) + 1) / N_SPEEDS) - 1.0) / (np.e - 1.0)
"""The five speeds as fractions of v_pref: 0.128851, 0.286231, 0.478454, 0.713236, 1.0."""
HEADING_STEP = 2.0 * np.pi / N_HEADINGS
"""Angle between neighbouring headings (rad)."""
HEADINGS: NDArray[np.float64] = np.arange(N_HEADINGS, dtype=np.float64) * HEADING_STEP


def unit_action_table() -> NDArray[np.float64]:
    """(81, 2) action velocities for v_pref = 1 (m/s, world frame)."""
    speeds = np.tile(SPEED_FRACTIONS, N_HEADINGS)  # (80,) speed-minor
    headings = np.repeat(HEADINGS, N_SPEEDS)  # (80,) rotation-major
    moving = np.stack([speeds * np.cos(headings), speeds * np.sin(headings)], axis=-1)
    return np.concatenate([np.zeros((1, 2)), moving], axis=0)


_UNIT_TABLE = unit_action_table()


def action_velocities(actions: NDArray[np.integer], v_pref: NDArray[np.floating] | float) -> NDArray[np.float64]:
    """Velocities (…, 2) in m/s of action indices (…,) for preferred speeds v_pref (…,)."""
    return _UNIT_TABLE[np.asarray(actions)] * np.asarray(v_pref, dtype=np.float64)[..., None]


def quantize_velocities(velocities: NDArray[np.floating], v_pref: NDArray[np.floating] | float) -> NDArray[np.int64]:
    """Index (…,) of the action nearest (Euclidean, in velocity space) to each velocity (…, 2).

    Speeds are scaled by each agent's v_pref, so the table is the agent's own action set. Ties go
    to the lowest index, as ``argmin`` over the whole table would give them.

    Only 11 of the 81 actions can be nearest: stop and the five speeds of the two headings that
    bracket the velocity's direction. For a speed s on a ray at angle gap φ from a velocity of
    norm r, the squared distance r² + s² − 2rs·cos φ grows with |φ|, so for every speed the
    angularly closest ray wins; bracketing with two rays keeps that ray even when ``arctan2``
    rounds a direction that lies exactly on a ray into the bin below. The candidates' distances
    are computed with the same arithmetic as the full table's, so the result is the full
    table's argmin, bit for bit, in a tenth of the time.
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    scale = np.asarray(v_pref, dtype=np.float64)[..., None]
    vx, vy = velocities[..., 0, None], velocities[..., 1, None]
    heading = np.mod(np.arctan2(vy[..., 0], vx[..., 0]), 2.0 * np.pi)
    lower = np.floor(heading / HEADING_STEP).astype(np.int64) % N_HEADINGS  # (…,)
    upper = (lower + 1) % N_HEADINGS
    # Ascending indices (stop, then the lower-numbered heading), so argmin's first-of-ties is the table's.
    first, second = np.minimum(lower, upper)[..., None], np.maximum(lower, upper)[..., None]
    speeds = np.arange(N_SPEEDS)
    zeros = np.zeros(lower.shape + (1,), dtype=np.int64)
    candidates = np.concatenate([zeros, 1 + N_SPEEDS * first + speeds, 1 + N_SPEEDS * second + speeds], axis=-1)  # (…, 11)
    # dx² + dy² is what a sum of squares over the last axis of length 2 computes, bit for bit.
    dx = vx - _UNIT_TABLE[candidates, 0] * scale
    dy = vy - _UNIT_TABLE[candidates, 1] * scale
    nearest: NDArray[np.int64] = np.take_along_axis(candidates, np.argmin(dx * dx + dy * dy, axis=-1)[..., None], axis=-1)[..., 0]
    return nearest


def quantize_to_action_velocities(
    velocities: NDArray[np.floating], v_pref: NDArray[np.floating] | float
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The nearest action indices and their velocities, (…,) and (…, 2)."""
    actions = quantize_velocities(velocities, v_pref)
    return actions, action_velocities(actions, v_pref)


# --------------------------------------------------------------------------- goal frame
#
# The ego-centric state (``crowdlens.sim.observe.ego_rows``) keeps no world orientation, so a
# Q-network on it cannot tell which world heading points at the goal. Learned policies
# therefore choose among the same 81 actions laid out in the *goal frame*: heading jπ/8 is
# measured from the robot→goal direction (as the ego frame's x axis is).


def rotate(velocities: NDArray[np.floating], angle: NDArray[np.floating] | float) -> NDArray[np.float64]:
    """Rotate (…, 2) vectors counter-clockwise by ``angle`` (…,) radians."""
    cos, sin = np.cos(angle), np.sin(angle)
    vx, vy = velocities[..., 0], velocities[..., 1]
    return np.stack([vx * cos - vy * sin, vx * sin + vy * cos], axis=-1)


def goal_frame_velocities(
    actions: NDArray[np.integer], v_pref: NDArray[np.floating] | float, goal_heading: NDArray[np.floating] | float
) -> NDArray[np.float64]:
    """World-frame velocities (…, 2) of goal-frame action indices (…,)."""
    return rotate(action_velocities(actions, v_pref), goal_heading)


def goal_frame_actions(
    velocities: NDArray[np.floating], v_pref: NDArray[np.floating] | float, goal_heading: NDArray[np.floating] | float
) -> NDArray[np.int64]:
    """The goal-frame action (…,) nearest to each world-frame velocity (…, 2)."""
    return quantize_velocities(rotate(np.asarray(velocities, dtype=np.float64), -np.asarray(goal_heading)), v_pref)
