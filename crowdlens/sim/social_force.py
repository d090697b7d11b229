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
from crowdlens.sim.geometry import time_to_collision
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
    candidates = np.concatenate([preferred[:, None, :], _UNIT_ACTIONS[None] * max_speed[:, None, None]], axis=1)  # (B, K, 2)
    rel_position = position(obs.humans)[:, None] - position(obs.robot)[:, None, None]  # (B, 1, N, 2)
    rel_velocity = velocity(obs.humans)[:, None] - candidates[:, :, None]  # (B, K, N, 2)
    radius_sum = (radius(obs.humans) + radius(obs.robot)[:, None] + clearance)[:, None]  # (B, 1, N)
    ttc = np.where(obs.human_mask[:, None], time_to_collision(rel_position, rel_velocity, radius_sum), np.inf)
    first_contact = ttc.min(axis=2)  # (B, K)
    safe = first_contact >= horizon
    deviation = np.sum((candidates - preferred[:, None]) ** 2, axis=-1)  # (B, K); 0 for the preferred one
    # Safe candidates rank by deviation; if none is safe, the latest contact wins (deviation breaks ties).
    cost = np.where(safe, deviation, np.inf)
    best = np.argmin(cost, axis=1)
    none_safe = ~safe.any(axis=1)
    if none_safe.any():
        latest = first_contact == first_contact.max(axis=1, keepdims=True)
        best = np.where(none_safe, np.argmin(np.where(latest, deviation, np.inf), axis=1), best)
    chosen: NDArray[np.float64] = candidates[np.arange(candidates.shape[0]), best]
    return chosen
