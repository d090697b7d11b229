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
    robot = np.asarray(obs.robot, dtype=np.float64)
    humans = np.asarray(obs.humans, dtype=np.float64)
    result = np.empty((robot.shape[0], 2), dtype=np.float64)
    v_des = params.speed_fraction * v_pref(robot)  # (B,) m/s
    _force_rows(
        position(robot),
        velocity(robot),
        goal(robot),
        radius(robot),
        v_des,
        position(humans),
        radius(humans),
        np.asarray(obs.human_mask, dtype=np.bool_),
        params.goal_gain,
        params.repulsion_strength,
        params.repulsion_range,
        params.stop_distance,
        params.cutoff,
        float(dt),
        result,
    )
    if params.lookahead > 0:
        result = lookahead_filter(obs, result, v_des, params.lookahead, params.clearance)
    return result


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _force_rows(
    robot_position: NDArray[np.float64],
    robot_velocity: NDArray[np.float64],
    robot_goal: NDArray[np.float64],
    robot_radius: NDArray[np.float64],
    v_des: NDArray[np.float64],
    human_position: NDArray[np.float64],
    human_radius: NDArray[np.float64],
    mask: NDArray[np.bool_],
    goal_gain: float,
    repulsion_strength: float,
    repulsion_range: float,
    stop_distance: float,
    cutoff: float,
    dt: float,
    out: NDArray[np.float64],
) -> None:
    """The force field and its guard (module docstring) row by row into ``out`` (B, 2), m/s.

    Per row: (B, 2) robot position, velocity and goal (m, m/s), (B,) radius and desired speed
    v_des, (B, N, 2) human positions, (B, N) radii and mask. Every operation is the IEEE one the
    formulas name, in their order (numba keeps it: no ``fastmath``), so the velocities are the
    same bits on every call, whatever the batch; padded humans take part with zero force, as
    masked terms of a sum do.
    """
    humans = mask.shape[1]
    surface = np.empty(humans)  # of the row's humans: surface distance (m) and unit normal human → robot
    normal = np.empty((humans, 2))
    for row in range(out.shape[0]):
        px, py = robot_position[row, 0], robot_position[row, 1]
        vx, vy = robot_velocity[row, 0], robot_velocity[row, 1]
        tx, ty = robot_goal[row, 0] - px, robot_goal[row, 1] - py
        goal_dist = np.sqrt(tx * tx + ty * ty)
        if goal_dist < 1e-6:  # at the goal: stand still
            out[row, 0], out[row, 1] = 0.0, 0.0
            continue
        desired = v_des[row]
        fx = goal_gain * (desired * (tx / goal_dist) - vx)
        fy = goal_gain * (desired * (ty / goal_dist) - vy)
        # Σ_j F_j, summed in human order from the first term (as a reduction over humans is).
        sx, sy = 0.0, 0.0
        for j in range(humans):
            ax, ay = px - human_position[row, j, 0], py - human_position[row, j, 1]
            centre_dist = max(np.sqrt(ax * ax + ay * ay), 1e-6)
            surface[j] = centre_dist - robot_radius[row] - human_radius[row, j]
            normal[j, 0], normal[j, 1] = ax / centre_dist, ay / centre_dist
            magnitude = repulsion_strength * np.exp(-surface[j] / repulsion_range) if mask[row, j] and surface[j] < cutoff else 0.0
            term_x, term_y = magnitude * normal[j, 0], magnitude * normal[j, 1]
            if j == 0:
                sx, sy = term_x, term_y
            else:
                sx, sy = sx + term_x, sy + term_y
        nx = vx + dt * (fx + sx)
        ny = vy + dt * (fy + sy)
        speed = np.sqrt(nx * nx + ny * ny)
        scale = min(1.0, desired / max(speed, 1e-12))
        nx, ny = nx * scale, ny * scale
        # Guard: drop the approaching component toward humans already within stop_distance.
        for j in range(humans):
            if mask[row, j] and surface[j] < stop_distance:
                toward = nx * normal[j, 0] + ny * normal[j, 1]  # < 0: moving toward human j
                if toward < 0.0:
                    nx, ny = nx - toward * normal[j, 0], ny - toward * normal[j, 1]
        out[row, 0], out[row, 1] = nx, ny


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
    robot = np.asarray(obs.robot, dtype=np.float64)
    humans = np.asarray(obs.humans, dtype=np.float64)
    chosen = np.empty_like(preferred, dtype=np.float64)
    _lookahead_rows(
        position(humans) - position(robot)[:, None],  # (B, N, 2)
        velocity(humans),
        radius(humans) + radius(robot)[:, None] + clearance,  # (B, N)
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
        contact = _first_contact(rel_position[row], humans_velocity[row], radius_sum[row], mask[row], px, py)
        if contact >= horizon:
            chosen[row, 0], chosen[row, 1] = px, py
            continue
        # The preferred velocity (candidate -1: deviation 0) is unsafe, and the latest contact so far.
        speed = max_speed[row]
        safe_k, safe_deviation = -1, np.inf
        latest_k, latest_contact, latest_deviation = -1, contact, 0.0
        for k in range(unit_actions.shape[0]):
            cx, cy = unit_actions[k, 0] * speed, unit_actions[k, 1] * speed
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
        if best < 0:
            chosen[row, 0], chosen[row, 1] = px, py
        else:
            chosen[row, 0], chosen[row, 1] = unit_actions[best, 0] * speed, unit_actions[best, 1] * speed
