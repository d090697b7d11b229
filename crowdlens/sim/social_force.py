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

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SocialForceParams
from crowdlens.sim.actions import unit_action_table
from crowdlens.sim.geometry import dot2, time_to_collision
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
    humans_velocity = velocity(obs.humans)
    radius_sum = radius(obs.humans) + radius(obs.robot)[:, None] + clearance  # (B, N)
    # The preferred velocity alone first: where it is safe (most rows) it is the answer and the 81
    # candidates need no scoring. The same elementwise arithmetic as there, so the same bits.
    ttc = np.where(obs.human_mask, time_to_collision(rel_position, humans_velocity - preferred[:, None], radius_sum), np.inf)
    chosen = preferred.copy()
    unsafe = ~(ttc.min(axis=1) >= horizon)
    if unsafe.any():
        chosen[unsafe] = nearest_safe_candidate(
            rel_position[unsafe],
            humans_velocity[unsafe],
            radius_sum[unsafe],
            obs.human_mask[unsafe],
            preferred[unsafe],
            max_speed[unsafe],
            horizon,
        )
    return chosen


def nearest_safe_candidate(
    rel_position: NDArray[np.float64],
    humans_velocity: NDArray[np.float64],
    radius_sum: NDArray[np.float64],
    human_mask: NDArray[np.bool_],
    preferred: NDArray[np.float64],
    max_speed: NDArray[np.float64],
    horizon: float,
) -> NDArray[np.float64]:
    """``lookahead_filter``'s choice scored over every candidate: the preferred velocity and the 81
    actions at ``max_speed``. Arguments per row: (b, N, 2) human − robot positions (m), (b, N, 2)
    human velocities (m/s), (b, N) radius sums with the clearance (m), (b, N) mask, (b, 2), (b,)."""
    candidates = np.concatenate([preferred[:, None, :], _UNIT_ACTIONS[None] * max_speed[:, None, None]], axis=1)  # (b, K, 2)
    rel_velocity = humans_velocity[:, None] - candidates[:, :, None]  # (b, K, N, 2)
    ttc = np.where(human_mask[:, None], time_to_collision(rel_position[:, None], rel_velocity, radius_sum[:, None]), np.inf)
    first_contact = ttc.min(axis=2)  # (b, K)
    safe = first_contact >= horizon
    offset = candidates - preferred[:, None]
    deviation = dot2(offset, offset)  # (b, K); 0 for the preferred one
    # Safe candidates rank by deviation; if none is safe, the latest contact wins (deviation breaks ties).
    cost = np.where(safe, deviation, np.inf)
    best = np.argmin(cost, axis=1)
    none_safe = ~safe.any(axis=1)
    if none_safe.any():
        latest = first_contact == first_contact.max(axis=1, keepdims=True)
        best = np.where(none_safe, np.argmin(np.where(latest, deviation, np.inf), axis=1), best)
    chosen: NDArray[np.float64] = candidates[np.arange(candidates.shape[0]), best]
    return chosen
