"""The batched crowd state: B episodes × A agents (agent 0 = robot, 1..N = humans)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crowdlens.sim.observe import JointObservation
from crowdlens.sim.scenarios import EpisodeInit


@dataclass(frozen=True, slots=True)
class CrowdState:
    """Full simulator state of B episodes, padded to A agents (world frame, SI units).

    Attributes:
        positions: (B, A, 2) m.
        velocities: (B, A, 2) m/s, the velocity executed in the last step.
        goals: (B, A, 2) m; hidden from the robot for humans.
        radii: (B, A) m.
        v_pref: (B, A) preferred speeds, m/s; hidden for humans.
        static: (B, A) humans that never move.
        active: (B, A) False for padding agents (episodes with fewer humans).
        theta: (B,) robot heading (rad); constant for the holonomic robot.
        time: (B,) simulated time (s).
        steps: (B,) steps taken.
        done: (B,) the episode has ended; its state no longer changes.
    """

    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    goals: NDArray[np.float64]
    radii: NDArray[np.float64]
    v_pref: NDArray[np.float64]
    static: NDArray[np.bool_]
    active: NDArray[np.bool_]
    theta: NDArray[np.float64]
    time: NDArray[np.float64]
    steps: NDArray[np.int64]
    done: NDArray[np.bool_]

    @property
    def batch_size(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_humans(self) -> NDArray[np.int64]:
        """(B,) number of real humans per episode."""
        count: NDArray[np.int64] = self.active[:, 1:].sum(axis=1)
        return count


def initial_state(inits: Sequence[EpisodeInit]) -> CrowdState:
    """Stack episode initial conditions into one padded batch (padding agents are inactive)."""
    batch = len(inits)
    n_agents = max(init.starts.shape[0] for init in inits)
    positions = np.zeros((batch, n_agents, 2))
    goals = np.zeros((batch, n_agents, 2))
    radii = np.zeros((batch, n_agents))
    v_pref = np.zeros((batch, n_agents))
    static = np.zeros((batch, n_agents), dtype=bool)
    active = np.zeros((batch, n_agents), dtype=bool)
    for b, init in enumerate(inits):
        a = init.starts.shape[0]
        positions[b, :a] = init.starts
        goals[b, :a] = init.goals
        radii[b, :a] = init.radii
        v_pref[b, :a] = init.v_pref
        static[b, :a] = init.static
        active[b, :a] = True
    # Padding agents sit far away so no geometric test can ever involve them.
    positions[~active] = 1e6
    goals[~active] = 1e6
    to_goal = goals[:, 0] - positions[:, 0]
    return CrowdState(
        positions=positions,
        velocities=np.zeros((batch, n_agents, 2)),
        goals=goals,
        radii=radii,
        v_pref=v_pref,
        static=static,
        active=active,
        theta=np.arctan2(to_goal[:, 1], to_goal[:, 0]),
        time=np.zeros(batch),
        steps=np.zeros(batch, dtype=np.int64),
        done=np.zeros(batch, dtype=bool),
    )


def observe(state: CrowdState) -> JointObservation:
    """The robot's observation: its full state and the humans' observable states."""
    robot = np.concatenate(
        [
            state.positions[:, 0],
            state.velocities[:, 0],
            state.radii[:, :1],
            state.goals[:, 0],
            state.v_pref[:, :1],
            state.theta[:, None],
        ],
        axis=1,
    )
    mask = state.active[:, 1:]
    humans = np.concatenate([state.positions[:, 1:], state.velocities[:, 1:], state.radii[:, 1:, None]], axis=2)
    humans = np.where(mask[..., None], humans, 0.0)
    return JointObservation(robot=robot, humans=humans, human_mask=mask)
