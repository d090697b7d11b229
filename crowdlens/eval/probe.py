"""The detector probe: vanilla CQL drives, every detector scores its proposal at every step.

The robot executes the greedy CQL action a = π(s) (no fallback), so every detector is scored
on the same states — the states a deployed detector would see — and a collision is what the
policy alone leads to. Per step the trace holds, for the proposal a (higher = riskier):

* ``ldm:<name>`` — G(h, a) of each LDM (nats);
* ``energy:<name>`` — E(h, a) = −log p(h | a) − log p̂(a) of each flow alone, without the
  LDM's backup (nats): what the backup adds;
* ``esm_novelty`` — the ensemble's novelty (std of the members' Q at the ensemble's own action,
  the quantity the ESM-NE gate thresholds);
* ``neg_ttc`` — minus the time to collision (s) with the nearest human if the robot kept the
  proposed velocity and every human their current one (−inf when no collision is ahead);
* ``neg_distance`` — minus the surface distance to the nearest human (m).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from crowdlens.eval.controllers import observation_tensors
from crowdlens.models.ensemble import ensemble_choice
from crowdlens.models.flow import LatentFlow
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.sim.actions import goal_frame_velocities
from crowdlens.sim.geometry import time_to_collision
from crowdlens.sim.observe import JointObservation, goal_heading, position, radius, v_pref, velocity
from crowdlens.sim.rollout import Command


def geometric_scores(obs: JointObservation, robot_velocity: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    """The non-learned baselines of one step: ``neg_ttc`` (s) and ``neg_distance`` (m), (B,) each.

    Args:
        obs: the joint observation (world frame).
        robot_velocity: (B, 2) the velocity the robot would execute (m/s, world frame).
    """
    rel_position = position(obs.humans) - position(obs.robot)[:, None, :]  # (B, N, 2)
    rel_velocity = velocity(obs.humans) - robot_velocity[:, None, :]
    radius_sum = radius(obs.humans) + radius(obs.robot)[:, None]
    ttc = np.where(obs.human_mask, time_to_collision(rel_position, rel_velocity, radius_sum), np.inf)
    gap = np.where(obs.human_mask, np.linalg.norm(rel_position, axis=-1) - radius_sum, np.inf)
    return {"neg_ttc": -ttc.min(axis=1), "neg_distance": -gap.min(axis=1)}


@dataclass(frozen=True, slots=True)
class DetectorProbe:
    """Greedy CQL with every detector's score traced (see the module docstring).

    Attributes:
        policy: the vanilla CQL Q-network that acts.
        ldms: name → an LDM built on ``policy``.
        flows: name → a flow built on ``policy``.
        ensemble: the ensemble's members (empty: no novelty score).
    """

    policy: QNetwork
    ldms: Mapping[str, LDMNetwork] = field(default_factory=dict)
    flows: Mapping[str, LatentFlow] = field(default_factory=dict)
    ensemble: Sequence[QNetwork] = ()

    @torch.inference_mode()
    def __call__(self, obs: JointObservation) -> Command:
        ego, mask = observation_tensors(obs)
        out = self.policy(ego, mask)
        proposal = out.q.argmax(dim=1)
        action = proposal.numpy().astype(np.int64)
        world = goal_frame_velocities(action, v_pref(obs.robot), goal_heading(obs.robot))
        trace: dict[str, NDArray[np.float64]] = {}
        for name, ldm in self.ldms.items():
            trace[f"ldm:{name}"] = ldm(out.latent).gather(1, proposal[:, None])[:, 0].double().numpy()
        for name, flow in self.flows.items():
            trace[f"energy:{name}"] = flow.energy(out.latent, proposal).double().numpy()
        if self.ensemble:
            _, spread = ensemble_choice(torch.stack([m(ego, mask).q for m in self.ensemble]))
            trace["esm_novelty"] = spread.double().numpy()
        trace.update(geometric_scores(obs, world))
        return Command(world, action, trace)
