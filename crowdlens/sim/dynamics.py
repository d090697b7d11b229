"""One simulator step as a pure function: humans' ORCA, robot motion, collisions, rewards.

Step order (CrowdNav's ``step``, with one documented deviation):

1. Every moving human computes its new velocity with ORCA from the current positions and
   velocities (it sees the other humans and, if visible, the robot with its last velocity).
   Static humans keep zero velocity. With ``human_action_quantization`` the velocity is
   snapped to the nearest of the human's 81 discrete actions.
2. The robot's command is clipped to its v_pref (holonomic).
3. Collision test on the relative motion over the step: the closest robot–human distance of
   the segment travelled in ``dt``, minus both radii, gives d_min. CrowdNav uses the humans'
   previous velocity here; we use the velocities actually executed in this step, so every
   recorded collision is one that happens in the simulated motion.
4. Everybody moves: p += v·dt. The goal is reached if the robot ends within its radius of its goal.
5. Reward and end (eq. 3): collision → −0.25, terminated; goal → +1, terminated;
   otherwise the discomfort term 0.5·(d_min − 0.2)·dt if d_min < 0.2; the episode is
   truncated (timeout) once its time reaches the limit. Human–human contact is not terminal.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SimConfig
from crowdlens.sim.actions import quantize_to_action_velocities
from crowdlens.sim.orca import orca_velocities
from crowdlens.sim.state import CrowdState

EVENT_NONE, EVENT_DISCOMFORT, EVENT_COLLISION, EVENT_GOAL, EVENT_TIMEOUT = 0, 1, 2, 3, 4


class Event(enum.IntEnum):
    """What happened in a step (the ending events close the episode)."""

    NONE = EVENT_NONE
    DISCOMFORT = EVENT_DISCOMFORT
    COLLISION = EVENT_COLLISION
    GOAL = EVENT_GOAL
    TIMEOUT = EVENT_TIMEOUT


@dataclass(frozen=True, slots=True)
class StepResult:
    """Per-episode outcome of one step, (B,) arrays; rows already done are zero / NONE."""

    reward: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    event: NDArray[np.int8]
    d_min: NDArray[np.float64]
    """Closest robot–human surface distance during the step (m); +inf without humans."""
    robot_velocity: NDArray[np.float64]
    """(B, 2) the velocity the robot executed (m/s)."""


def clip_speed(velocities: NDArray[np.float64], max_speed: NDArray[np.float64]) -> NDArray[np.float64]:
    """Scale each (…, 2) velocity down to at most ``max_speed`` (…,)."""
    speed = np.hypot(velocities[..., 0], velocities[..., 1])
    scale = np.minimum(1.0, max_speed / np.maximum(speed, 1e-12))
    return velocities * scale[..., None]


def preferred_velocities(state: CrowdState) -> NDArray[np.float64]:
    """(B, A, 2) goal − position clipped to each agent's v_pref; zero for static agents."""
    pref = clip_speed(state.goals - state.positions, state.v_pref)
    return np.where(state.static[..., None], 0.0, pref)


def human_velocities(state: CrowdState, cfg: SimConfig) -> NDArray[np.float64]:
    """(B, A, 2) new ORCA velocities of the humans (column 0, the robot, is left zero)."""
    visible = None
    if not cfg.robot_visible:
        visible = np.ones_like(state.active)
        visible[:, 0] = False
    velocities = orca_velocities(
        state.positions,
        state.velocities,
        state.radii,
        preferred_velocities(state),
        state.v_pref,
        neighbor_dist=cfg.orca.neighbor_dist,
        max_neighbors=cfg.orca.max_neighbors,
        time_horizon=cfg.orca.time_horizon,
        dt=cfg.dt,
        safety_space=cfg.orca.radius_pad,
        visible=visible,
        active=state.active,
    )
    if cfg.human_action_quantization:
        _, velocities = quantize_to_action_velocities(velocities, state.v_pref)
    velocities[:, 0] = 0.0
    velocities[state.static | ~state.active] = 0.0
    return velocities


@numba.njit(cache=True, fastmath=False)
def _advance_kernel(
    positions: NDArray[np.float64],
    velocities: NDArray[np.float64],
    goals: NDArray[np.float64],
    radii: NDArray[np.float64],
    active: NDArray[np.bool_],
    done: NDArray[np.bool_],
    steps: NDArray[np.int64],
    dt: float,
    max_steps: int,
    discomfort_dist: float,
    discomfort_factor: float,
    success_reward: float,
    collision_penalty: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int8]]:
    """Move every agent, test robot–human contact over the step, score the step (eq. 3).

    The contact test is the closest approach of the relative motion segment over ``dt``
    (other − robot positions, velocities as executed), minus the radius sum. Returns new
    positions (B, A, 2), d_min (B,) in m (+inf when done or without humans), reward (B,) and
    the ``Event`` code (B,). Done episodes are copied unchanged.
    """
    n_eps, n_agents = positions.shape[0], positions.shape[1]
    new_positions = positions.copy()
    d_min = np.full(n_eps, np.inf)
    reward = np.zeros(n_eps)
    event = np.zeros(n_eps, dtype=np.int8)
    for b in range(n_eps):
        if done[b]:
            continue
        rx, ry = positions[b, 0, 0], positions[b, 0, 1]
        rvx, rvy = velocities[b, 0, 0], velocities[b, 0, 1]
        for j in range(1, n_agents):
            if not active[b, j]:
                continue
            px, py = positions[b, j, 0] - rx, positions[b, j, 1] - ry
            tx, ty = (velocities[b, j, 0] - rvx) * dt, (velocities[b, j, 1] - rvy) * dt
            length2 = tx * tx + ty * ty
            u = 0.0
            if length2 > 1e-12:
                u = min(1.0, max(0.0, -(px * tx + py * ty) / length2))
            cx, cy = px + u * tx, py + u * ty
            gap = np.sqrt(cx * cx + cy * cy) - radii[b, 0] - radii[b, j]
            if gap < d_min[b]:
                d_min[b] = gap
        for a in range(n_agents):
            new_positions[b, a, 0] = positions[b, a, 0] + velocities[b, a, 0] * dt
            new_positions[b, a, 1] = positions[b, a, 1] + velocities[b, a, 1] * dt
        gx, gy = new_positions[b, 0, 0] - goals[b, 0, 0], new_positions[b, 0, 1] - goals[b, 0, 1]
        if d_min[b] < 0.0:
            reward[b] = collision_penalty
            event[b] = EVENT_COLLISION
        elif np.sqrt(gx * gx + gy * gy) < radii[b, 0]:
            reward[b] = success_reward
            event[b] = EVENT_GOAL
        else:
            if d_min[b] < discomfort_dist:
                reward[b] = discomfort_factor * (d_min[b] - discomfort_dist) * dt
                event[b] = EVENT_DISCOMFORT
            if steps[b] + 1 >= max_steps:
                event[b] = EVENT_TIMEOUT
    return new_positions, d_min, reward, event


def transition(state: CrowdState, robot_command: NDArray[np.float64], cfg: SimConfig) -> tuple[CrowdState, StepResult]:
    """Advance every running episode by one step of ``cfg.dt``.

    Args:
        state: the batch state; episodes with ``done`` stay frozen.
        robot_command: (B, 2) commanded robot velocity (m/s, world frame).
        cfg: simulator settings.

    Returns:
        The new state and the per-episode step result.
    """
    running = ~state.done
    robot_velocity = clip_speed(np.asarray(robot_command, dtype=np.float64), state.v_pref[:, 0])
    velocities = human_velocities(state, cfg)
    velocities[:, 0] = robot_velocity
    positions, d_min, reward, event = _advance_kernel(
        state.positions,
        velocities,
        state.goals,
        state.radii,
        state.active,
        state.done,
        state.steps,
        cfg.dt,
        cfg.max_steps,
        cfg.discomfort_dist,
        cfg.discomfort_penalty_factor,
        cfg.success_reward,
        cfg.collision_penalty,
    )
    terminated = (event == EVENT_COLLISION) | (event == EVENT_GOAL)
    truncated = event == EVENT_TIMEOUT
    steps = state.steps + running
    new_state = CrowdState(
        positions=positions,
        velocities=np.where(running[:, None, None], velocities, state.velocities),
        goals=state.goals,
        radii=state.radii,
        v_pref=state.v_pref,
        static=state.static,
        active=state.active,
        theta=state.theta,
        time=steps * np.float64(cfg.dt),
        steps=steps,
        done=state.done | terminated | truncated,
    )
    result = StepResult(
        reward=reward,
        terminated=terminated,
        truncated=truncated,
        event=event,
        d_min=d_min,
        robot_velocity=robot_velocity,
    )
    return new_state, result
