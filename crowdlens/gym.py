"""A single-episode Gymnasium environment over the crowdlens simulator (extra ``crowdlens[gym]``).

Importing this module registers ``crowdlens/CrowdNav-v0``::

    import gymnasium as gym
    import crowdlens.gym  # noqa: F401  (registers the id)
    env = gym.make("crowdlens/CrowdNav-v0", scenario="circle", n_humans=4)
    obs, info = env.reset(seed=0)

Observation: the ego-centric rows (N, 13) float32 of ``crowdlens.sim.observe.ego_rows``.
Action: ``Discrete(81)``, the paper's eq. 4 actions in CrowdNav's order.
Reward: eq. 3. ``terminated``: collision or goal. ``truncated``: the 25 s time limit.
``info``: ``episode_seed``, ``event`` (none / discomfort / collision / goal / timeout), ``d_min`` (m).

Seeding: ``reset(seed=s)`` starts episode seed s; each later ``reset()`` without a seed takes
the next episode seed (s + 1, s + 2, ...), the same episodes as ``crowdlens simulate --seed s``.
Version history: v0 — initial release.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from crowdlens.config import SimConfig, override
from crowdlens.sim.actions import N_ACTIONS, action_velocities
from crowdlens.sim.dynamics import Event
from crowdlens.sim.env import CrowdEnv
from crowdlens.sim.observe import EGO_DIM, JointObservation, ego_rows, v_pref

ENV_ID = "crowdlens/CrowdNav-v0"
OBS_BOUND = 100.0


class CrowdNavEnv(gymnasium.Env[np.ndarray, np.int64]):
    """One crowd-navigation episode at a time, with the Gymnasium API."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, sim: SimConfig | None = None, **overrides: Any) -> None:
        self.cfg = override(sim if sim is not None else SimConfig(), overrides)
        self._env = CrowdEnv(self.cfg)
        # Finite bounds (every feature is a distance in m or a speed in m/s of a ~10 m scene).
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(self.cfg.n_humans, EGO_DIM), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._next_seed: int | None = None
        self._obs: JointObservation | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._next_seed = int(seed)
        elif self._next_seed is None:
            self._next_seed = int(self.np_random.integers(0, 2**31 - 1))
        episode_seed = self._next_seed
        self._next_seed += 1
        self._obs = self._env.reset([episode_seed])
        return self._observation(), {"episode_seed": episode_seed}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS}), got {action!r}")
        velocity = action_velocities(np.array([int(action)]), v_pref(self._obs.robot))
        self._obs, result = self._env.step(velocity)
        info = {
            "episode_seed": int(self._env.episode_seeds[0]),
            "event": Event(int(result.event[0])).name.lower(),
            "d_min": float(result.d_min[0]),
        }
        return self._observation(), float(result.reward[0]), bool(result.terminated[0]), bool(result.truncated[0]), info

    def _observation(self) -> np.ndarray:
        assert self._obs is not None
        rows: NDArray[np.float32] = ego_rows(self._obs.robot, self._obs.humans)[0].astype(np.float32)
        return rows


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="crowdlens.gym:CrowdNavEnv")
