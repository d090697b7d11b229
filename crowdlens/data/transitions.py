"""Transition arrays: the in-memory training view of one or more datasets.

Every row is one step (s_t, a_t, r_t, s_{t+1}) of a demonstration episode. States are in
the world frame (see ``crowdlens.sim.observe``); models turn them into ego-centric rows
with ``crowdlens.sim.observe.ego_rows``. Datasets with different human counts are padded
to the largest count and masked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, slots=True)
class TransitionArrays:
    """Aligned arrays of M transitions (N = largest human count).

    Attributes:
        robot: (M, 9) float32 robot full state at t (px, py, vx, vy, radius, gx, gy, v_pref, theta).
        humans: (M, N, 5) float32 humans' observable states at t (px, py, vx, vy, radius).
        human_mask: (M, N) bool, True for real humans.
        action: (M,) int64 executed action index in [0, 81).
        reward: (M,) float32 reward of the transition (paper eq. 3).
        next_robot: (M, 9) float32 robot state at t + 1.
        next_humans: (M, N, 5) float32.
        next_human_mask: (M, N) bool.
        terminal: (M,) bool, the episode ended in an MDP terminal state (collision or goal).
        timeout: (M,) bool, the episode was truncated by the time limit after this step (bootstrap).
        episode: (M,) int64 episode seed (unique within a dataset).
        step: (M,) int64 step index within the episode.
        dt: simulation step (s), for the per-step discount γ^(dt·v_pref).
    """

    robot: NDArray[np.float32]
    humans: NDArray[np.float32]
    human_mask: NDArray[np.bool_]
    action: NDArray[np.int64]
    reward: NDArray[np.float32]
    next_robot: NDArray[np.float32]
    next_humans: NDArray[np.float32]
    next_human_mask: NDArray[np.bool_]
    terminal: NDArray[np.bool_]
    timeout: NDArray[np.bool_]
    episode: NDArray[np.int64]
    step: NDArray[np.int64]
    dt: float

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def select(self, index: NDArray[np.integer] | NDArray[np.bool_]) -> TransitionArrays:
        """The subset of rows ``index`` (an index array or a boolean mask)."""
        return TransitionArrays(
            robot=self.robot[index],
            humans=self.humans[index],
            human_mask=self.human_mask[index],
            action=self.action[index],
            reward=self.reward[index],
            next_robot=self.next_robot[index],
            next_humans=self.next_humans[index],
            next_human_mask=self.next_human_mask[index],
            terminal=self.terminal[index],
            timeout=self.timeout[index],
            episode=self.episode[index],
            step=self.step[index],
            dt=self.dt,
        )
