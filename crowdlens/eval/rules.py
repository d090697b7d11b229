"""The rule-based controllers (``force``, ``orca``): the policy is always in charge.

Kept apart from the learned controllers so that evaluating a rule-based method never imports
torch (a sweep of rule-based cells, and each of its worker processes, starts ~2 s sooner).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdlens.eval.records import Controller
from crowdlens.sim.observe import JointObservation
from crowdlens.sim.policies import RobotPolicy
from crowdlens.sim.rollout import Command


@dataclass(frozen=True, slots=True)
class RuleController:
    """``force`` or ``orca``: the rule-based policy is always in charge; its trace is the learned controllers' with nothing learned."""

    policy: RobotPolicy

    def __call__(self, obs: JointObservation) -> Command:
        batch = obs.batch_size
        nan = np.full(batch, np.nan)
        return Command(
            self.policy(obs),
            np.full(batch, -1, dtype=np.int64),
            {
                "controller": np.full(batch, Controller.POLICY, dtype=np.int8),
                "policy_action": np.full(batch, -1, dtype=np.int64),
                "ldm_value": nan,
                "delta": nan.copy(),
                "novelty": nan.copy(),
                "admissible": np.full(batch, -1, dtype=np.int16),
            },
        )
