"""What an evaluation run keeps of each episode: the simulator record plus the controller's trace."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crowdlens.sim.rollout import EpisodeRecord


class Controller(enum.IntEnum):
    """Who chose the robot's action at a step."""

    POLICY = 0
    """The learned (or pure rule-based) policy."""
    FALLBACK = 1
    """The social-force risk-avoiding policy, after the detector fired."""


@dataclass(frozen=True, slots=True)
class EvalEpisode:
    """One evaluation episode with T steps.

    Attributes:
        record: the simulator's record (trajectories, actions, rewards, events).
        method: evaluation method (a name of ``crowdlens.eval.methods.METHODS``).
        ldm_value: (T,) G(h_t, π(s_t)) in nats; NaN when the method has no LDM.
        delta: (T,) the LDM threshold δ = m + kσ in nats; NaN without LDM.
        novelty: (T,) the ensemble's novelty (std of the members' Q at the chosen action); NaN without ensemble.
        novelty_threshold: the novelty threshold; NaN when unused.
        controller: (T,) ``Controller`` codes (int8).
        policy_action: (T,) the action the learned policy proposed (−1 for rule-based methods).
        decision_ms: (K,) latencies (ms) of K single-state decisions timed at batch 1 on this episode's states.
        latents: (T, D) float32 latent h of the policy at each step, or None when not saved.
        admissible: (T,) int16 how many actions the LDM filter admitted (G(h, a) < δ), or None
            for methods without the filter.
    """

    record: EpisodeRecord
    method: str
    ldm_value: NDArray[np.float64]
    delta: NDArray[np.float64]
    novelty: NDArray[np.float64]
    novelty_threshold: float
    controller: NDArray[np.int8]
    policy_action: NDArray[np.int64]
    decision_ms: NDArray[np.float64]
    latents: NDArray[np.float32] | None = None
    admissible: NDArray[np.int16] | None = None

    @property
    def filter_override(self) -> NDArray[np.bool_] | None:
        """(T,) the filter executed another action than the policy's argmax (None without filter)."""
        if self.admissible is None:
            return None
        override: NDArray[np.bool_] = (self.controller == Controller.POLICY) & (self.record.actions != self.policy_action)
        return override

    @property
    def fallback_steps(self) -> int:
        return int(np.count_nonzero(self.controller == Controller.FALLBACK))

    @property
    def switches(self) -> NDArray[np.int64]:
        """Step indices t where the controller in charge differs from step t − 1."""
        return np.flatnonzero(np.diff(self.controller.astype(np.int64)) != 0) + 1
