"""The cautious social-force robot policy (paper §IV.E; Helbing & Molnár 1995, CrowdNav++ form).

For the robot at p with velocity v, radius r, goal g and preferred speed v_pref:

    F_goal = K·(v_des·e_goal − v),                 v_des = speed_fraction·v_pref
    F_j    = A·exp((r + r_j − d_j)/B)·n_j          for every human within ``cutoff`` (surface)
    v'     = clip(v + dt·(F_goal + Σ_j F_j), v_des)

with n_j the unit vector from human j to the robot. "Cautious" means a low attraction K and a
high repulsion A (paper: "the attractive force is set relatively lower and the repulsive
force is set to be high"). As a last guard, the velocity component toward any human closer
than ``stop_distance`` (surface to surface) is removed, so the robot never closes in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SocialForceParams
from crowdlens.sim.observe import JointObservation, goal, position, radius, v_pref, velocity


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
    return np.where((goal_dist < 1e-6)[:, None], 0.0, new_velocity)
