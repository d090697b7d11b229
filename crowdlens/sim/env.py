"""``CrowdEnv``: the stateful shell around the pure simulator core, batched over episodes.

A single episode is B = 1. Episodes that end stay frozen while the others go on; episodes in
one batch may have different numbers of humans (padding + mask).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SimConfig
from crowdlens.seeding import episode_rng
from crowdlens.sim.dynamics import StepResult, transition
from crowdlens.sim.observe import JointObservation
from crowdlens.sim.scenarios import EpisodeInit, sample_episodes
from crowdlens.sim.state import CrowdState, initial_state, observe


def sample_inits(cfg: SimConfig | Sequence[SimConfig], episode_seeds: Sequence[int] | NDArray[np.integer]) -> list[EpisodeInit]:
    """Initial conditions of each episode seed (one config for all, or one per episode)."""
    seeds = [int(s) for s in episode_seeds]
    if isinstance(cfg, SimConfig):
        return sample_episodes(cfg, [episode_rng(s) for s in seeds])
    cfgs = list(cfg)
    if len(cfgs) != len(seeds):
        raise ValueError("need one config per episode seed")
    inits: list[EpisodeInit | None] = [None] * len(seeds)
    for group_cfg in dict.fromkeys(cfgs):  # episodes sharing a config are sampled together
        rows = [i for i, c in enumerate(cfgs) if c == group_cfg]
        for i, init in zip(rows, sample_episodes(group_cfg, [episode_rng(seeds[i]) for i in rows]), strict=True):
            inits[i] = init
    return inits  # type: ignore[return-value]


class CrowdEnv:
    """B crowd-navigation episodes stepped together.

    The step rules (and their deviations from CrowdNav) are in ``crowdlens.sim.dynamics``.
    All episodes share the step settings of ``cfg`` (dt, time limit, rewards, visibility);
    ``reset`` may take per-episode configs for scenario and human count.
    """

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        self._state: CrowdState | None = None
        self.episode_seeds: NDArray[np.int64] = np.zeros(0, dtype=np.int64)

    @property
    def state(self) -> CrowdState:
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    def reset(self, episode_seeds: Sequence[int] | NDArray[np.integer], cfgs: Sequence[SimConfig] | None = None) -> JointObservation:
        """Start one episode per seed; returns the first observation."""
        self.episode_seeds = np.asarray(episode_seeds, dtype=np.int64)
        self._state = initial_state(sample_inits(self.cfg if cfgs is None else cfgs, self.episode_seeds))
        return observe(self._state)

    def reset_to(self, inits: Sequence[EpisodeInit], episode_seeds: Sequence[int] | None = None) -> JointObservation:
        """Start from given initial conditions (hand-built test cases)."""
        self.episode_seeds = np.asarray(episode_seeds if episode_seeds is not None else range(len(inits)), dtype=np.int64)
        self._state = initial_state(inits)
        return observe(self._state)

    def step(self, robot_command: NDArray[np.float64]) -> tuple[JointObservation, StepResult]:
        """Apply (B, 2) robot velocities (m/s); finished episodes ignore theirs."""
        self._state, result = transition(self.state, robot_command, self.cfg)
        return observe(self._state), result

    @property
    def done(self) -> NDArray[np.bool_]:
        return self.state.done
