"""The cautious social-force robot policy (paper §IV.E; Helbing & Molnár 1995, CrowdNav++ form).

For the robot at p with velocity v, radius r, goal g and preferred speed v_pref:

    F_goal = K·(v_des·e_goal − v),                 v_des = speed_fraction·v_pref
    F_j    = A·exp((r + r_j − d_j)/B)·n_j          for every human within ``cutoff`` (surface)
    v'     = clip(v + dt·(F_goal + Σ_j F_j), v_des)

with n_j the unit vector from human j to the robot. "Cautious" means a low attraction K and a
high repulsion A (paper: "the attractive force is set relatively lower and the repulsive
force is set to be high"). As a last guard, the velocity component toward any human closer
than ``stop_distance`` (surface to surface) is removed, so the robot never closes in.

With ``lookahead`` > 0 a collision filter follows (``lookahead_filter``): the force's velocity
is kept only if, at constant velocities, it touches no human within the look-ahead; otherwise
the closest velocity that does not is taken — the force field reacts to where people are, the
filter to where they are going.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SocialForceParams
from crowdlens.sim.actions import unit_action_table
from crowdlens.sim.observe import JointObservation, goal, position, radius, v_pref, velocity

_UNIT_ACTIONS = unit_action_table()  # (81, 2), v_pref = 1


def social_force_velocities(obs: JointObservation, params: SocialForceParams, dt: float) -> NDArray[np.float64]:
    """(B, 2) robot velocities (m/s, world frame) from the joint observation."""
    robot = obs.robot
    robot_position, robot_velocity = position(robot), velocity(robot)
    to_goal = goal(robot) - robot_position
    goal_dist = np.linalg.norm(to_goal, axis=1)
    v_des = params.speed_fraction * v_pref(robot)
    e_goal = to_goal / np.maximum(goal_dist, 1e-6)[:, None]
    force = params.goal_gain * (v_des[:, None] * e_goal - robot_velocity)  # (B, 2)

    away = robot_position[:, None, :] - position(obs.humans)  # (B, N, 2) human → robot
    centre_dist = np.maximum(np.linalg.norm(away, axis=2), 1e-6)
    normal = away / centre_dist[..., None]
    surface = centre_dist - radius(robot)[:, None] - radius(obs.humans)
    near = obs.human_mask & (surface < params.cutoff)
    magnitude = np.where(near, params.repulsion_strength * np.exp(-surface / params.repulsion_range), 0.0)
    force = force + np.sum(magnitude[..., None] * normal, axis=1)

    new_velocity = robot_velocity + dt * force
    speed = np.linalg.norm(new_velocity, axis=1)
    new_velocity *= np.minimum(1.0, v_des / np.maximum(speed, 1e-12))[:, None]

    # Guard: drop the approaching component toward humans already within stop_distance.
    too_close = obs.human_mask & (surface < params.stop_distance)
    for j in np.flatnonzero(too_close.any(axis=0)):
        toward = np.sum(new_velocity * normal[:, j], axis=1)  # < 0: moving toward human j
        cut = too_close[:, j] & (toward < 0.0)
        new_velocity[cut] -= toward[cut, None] * normal[cut, j]
    at_goal = (goal_dist < 1e-6)[:, None]
    result: NDArray[np.float64] = np.where(at_goal, 0.0, new_velocity)
    if params.lookahead > 0:
        result = lookahead_filter(obs, result, v_des, params.lookahead, params.clearance)
    return result


def lookahead_filter(
    obs: JointObservation, preferred: NDArray[np.float64], max_speed: NDArray[np.float64], horizon: float, clearance: float
) -> NDArray[np.float64]:
    """Replace velocities that would touch a human within ``horizon`` seconds (constant-velocity prediction).

    Args:
        obs: the joint observation (world frame).
        preferred: (B, 2) the velocities to keep when safe (m/s).
        max_speed: (B,) the largest candidate speed (m/s).
        horizon: look-ahead (s).
        clearance: margin added to the radius sums (m).

    Returns:
        (B, 2): ``preferred`` where it is safe; else the safe candidate nearest to it (the 81
        actions scaled to ``max_speed``); else the candidate whose first contact is latest.
    """
    rel_position = position(obs.humans) - position(obs.robot)[:, None]  # (B, N, 2)
    radius_sum = radius(obs.humans) + radius(obs.robot)[:, None] + clearance  # (B, N)
    chosen = np.empty_like(preferred, dtype=np.float64)
    _lookahead_rows(
        rel_position,
        np.asarray(velocity(obs.humans), dtype=np.float64),
        np.asarray(radius_sum, dtype=np.float64),
        np.asarray(obs.human_mask, dtype=np.bool_),
        np.asarray(preferred, dtype=np.float64),
        np.asarray(max_speed, dtype=np.float64),
        float(horizon),
        _UNIT_ACTIONS,
        chosen,
    )
    return chosen


@numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")
def _first_contact(
    rel_position: NDArray[np.float64],
    humans_velocity: NDArray[np.float64],
    radius_sum: NDArray[np.float64],
    mask: NDArray[np.bool_],
    vx: float,
    vy: float,
) -> float:
    """The earliest ``time_to_collision`` (s) of a robot moving at (vx, vy) with any real human of one row.

    The arithmetic of ``crowdlens.sim.geometry.time_to_collision`` operation for operation (no
    fused multiply-adds: numba keeps IEEE order without ``fastmath``), so the same bits.
    """
    first = np.inf
    for j in range(mask.shape[0]):
        if not mask[j]:
            continue
        px, py = rel_position[j, 0], rel_position[j, 1]
        rx, ry = humans_velocity[j, 0] - vx, humans_velocity[j, 1] - vy
        c = (px * px + py * py) - radius_sum[j] * radius_sum[j]
        b = px * rx + py * ry
        a = rx * rx + ry * ry
        disc = b * b - a * c
        if c <= 0.0:
            t = 0.0
        elif b < 0.0 and disc >= 0.0 and a > 0.0:
            t = (-b - np.sqrt(max(disc, 0.0))) / a
        else:
            t = np.inf
        if t < first:
            first = t
    return first


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _lookahead_rows(
    rel_position: NDArray[np.float64],
    humans_velocity: NDArray[np.float64],
    radius_sum: NDArray[np.float64],
    mask: NDArray[np.bool_],
    preferred: NDArray[np.float64],
    max_speed: NDArray[np.float64],
    horizon: float,
    unit_actions: NDArray[np.float64],
    chosen: NDArray[np.float64],
) -> None:
    """``lookahead_filter`` row by row into ``chosen`` (B, 2). Arguments per row: (B, N, 2) human − robot
    positions (m), (B, N, 2) human velocities (m/s), (B, N) radius sums with the clearance (m), (B, N)
    mask, (B, 2) preferred velocities, (B,) candidate speeds, the horizon (s), the (81, 2) unit actions.

    A row whose preferred velocity is safe keeps it. Otherwise the 82 candidates (the preferred
    velocity, then the 81 actions at the row's speed) are scored: the safe one with the smallest
    squared deviation from the preferred velocity wins, the first on ties; if none is safe, the one
    whose first contact is latest, the smallest deviation (then the first) among those.
    """
    for row in range(preferred.shape[0]):
        px, py = preferred[row, 0], preferred[row, 1]
        if _first_contact(rel_position[row], humans_velocity[row], radius_sum[row], mask[row], px, py) >= horizon:
            chosen[row, 0], chosen[row, 1] = px, py
            continue
        speed = max_speed[row]
        safe_k, safe_deviation = -1, np.inf
        latest_k, latest_contact, latest_deviation = 0, -np.inf, np.inf
        for k in range(unit_actions.shape[0] + 1):
            cx, cy = (px, py) if k == 0 else (unit_actions[k - 1, 0] * speed, unit_actions[k - 1, 1] * speed)
            contact = _first_contact(rel_position[row], humans_velocity[row], radius_sum[row], mask[row], cx, cy)
            ox, oy = cx - px, cy - py
            deviation = ox * ox + oy * oy
            if contact >= horizon:
                if deviation < safe_deviation:
                    safe_k, safe_deviation = k, deviation
            elif safe_k < 0:
                if contact > latest_contact or (contact == latest_contact and deviation < latest_deviation):
                    latest_k, latest_contact, latest_deviation = k, contact, deviation
        best = safe_k if safe_k >= 0 else latest_k
        if best == 0:
            chosen[row, 0], chosen[row, 1] = px, py
        else:
            chosen[row, 0], chosen[row, 1] = unit_actions[best - 1, 0] * speed, unit_actions[best - 1, 1] * speed
