"""The evaluated methods as batched controllers: observations → a ``Command`` with its trace.

* ``cql``: greedy on the Q-network.
* ``cql-ldm``: eq. 9 — if G(h_t, π(s_t)) ≥ δ = m + kσ, the social-force action is executed
  instead of π(s_t).
* ``cql-esm``: an ensemble of Q-networks; the action maximises the mean advantage
  A_k(s, a) = Q_k(s, a) − Σ_a' softmax(Q_k(s, ·))_a' Q_k(s, a') (each member's own Boltzmann
  baseline removes per-member offsets; paper §V.B).
* ``cql-esm-ne``: the same with novelty = std over members of Q_k(s, a*); at or above the
  threshold the social-force action is executed (ThriftyDAgger-style gate).
* ``force`` / ``orca``: the rule-based policies.

Every learned controller makes one batched network call per step. The trace of each step
holds the controller in charge, the policy's proposal, G, δ and the novelty (NaN when unused),
and optionally the latent h.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from crowdlens.eval.records import Controller
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.sim.actions import goal_frame_velocities
from crowdlens.sim.observe import JointObservation, goal_heading
from crowdlens.sim.policies import RobotPolicy
from crowdlens.sim.rollout import Command
from crowdlens.train.features import ego_tensor

METHODS: tuple[str, ...] = ("cql", "cql-ldm", "cql-esm", "cql-esm-ne", "force", "orca")
LEARNED = frozenset({"cql", "cql-ldm", "cql-esm", "cql-esm-ne"})


def observation_tensors(obs: JointObservation) -> tuple[Tensor, Tensor]:
    """Ego rows (B, N, 13) float32 with padding rows zeroed, and the mask (B, N) bool."""
    return ego_tensor(obs.robot, obs.humans, obs.human_mask), torch.from_numpy(obs.human_mask)


@dataclass(frozen=True, slots=True)
class LDMGate:
    """The LDM risk detector: fires when G(h, a) ≥ δ = m + k·σ (nats)."""

    network: LDMNetwork
    m: float
    sigma: float
    k: float

    @property
    def delta(self) -> float:
        return self.m + self.k * self.sigma


def ensemble_choice(q: Tensor) -> tuple[Tensor, Tensor]:
    """The ensemble's action and novelty from the members' Q-values ``q`` (K, B, A).

    Returns the action (B,) maximising the mean advantage Q_k − Σ softmax(Q_k)·Q_k, and the
    novelty (B,): the std over members of Q_k at that action.
    """
    baseline = (torch.softmax(q, dim=2) * q).sum(dim=2, keepdim=True)  # (K, B, 1)
    action = (q - baseline).mean(dim=0).argmax(dim=1)
    spread = q.gather(2, action[None, :, None].expand(q.shape[0], -1, 1))[..., 0].std(dim=0)
    return action, spread


def _nan(batch: int) -> NDArray[np.float64]:
    return np.full(batch, np.nan)


@dataclass(frozen=True, slots=True)
class LearnedController:
    """``cql``, ``cql-ldm``, ``cql-esm`` or ``cql-esm-ne`` over loaded torch modules.

    Attributes:
        policies: one Q-network (``cql``, ``cql-ldm``) or the ensemble members.
        fallback: the risk-avoiding policy (social force).
        gate: the LDM detector, for ``cql-ldm``.
        novelty_threshold: the ensemble gate, for ``cql-esm-ne`` (None: never falls back).
        keep_latents: add the first policy's latent h to the trace (``latent``).
    """

    policies: Sequence[QNetwork]
    fallback: RobotPolicy
    gate: LDMGate | None = None
    novelty_threshold: float | None = None
    keep_latents: bool = False

    @torch.inference_mode()
    def __call__(self, obs: JointObservation) -> Command:
        ego, mask = observation_tensors(obs)
        batch = obs.batch_size
        ldm_value, delta, novelty = _nan(batch), _nan(batch), _nan(batch)
        if len(self.policies) == 1:
            out = self.policies[0](ego, mask)
            latent = out.latent
            proposal = out.q.argmax(dim=1)
            fires = torch.zeros(batch, dtype=torch.bool)
            if self.gate is not None:
                g = self.gate.network(latent).gather(1, proposal[:, None])[:, 0]
                fires = g >= self.gate.delta
                ldm_value = g.double().numpy()
                delta = np.full(batch, self.gate.delta)
        else:
            outs = [policy(ego, mask) for policy in self.policies]
            latent = outs[0].latent
            proposal, spread = ensemble_choice(torch.stack([o.q for o in outs]))  # members' Q: (K, B, 81)
            novelty = spread.double().numpy()
            fires = torch.zeros(batch, dtype=torch.bool)
            if self.novelty_threshold is not None:
                fires = spread >= self.novelty_threshold
        policy_action = proposal.numpy().astype(np.int64)
        fallback_mask = fires.numpy()
        # The networks choose goal-frame actions (see crowdlens.sim.actions); the robot executes world velocities.
        velocity = goal_frame_velocities(policy_action, obs.robot[:, 7], goal_heading(obs.robot))
        action = policy_action.copy()
        if fallback_mask.any():
            velocity[fallback_mask] = self.fallback(obs)[fallback_mask]
            action[fallback_mask] = -1
        trace: dict[str, NDArray[np.generic]] = {
            "controller": np.where(fallback_mask, Controller.FALLBACK, Controller.POLICY).astype(np.int8),
            "policy_action": policy_action,
            "ldm_value": ldm_value,
            "delta": delta,
            "novelty": novelty,
        }
        if self.keep_latents:
            trace["latent"] = latent.numpy().astype(np.float32)
        return Command(velocity, action, trace)


@dataclass(frozen=True, slots=True)
class RuleController:
    """``force`` or ``orca``: the rule-based policy is always in charge."""

    policy: RobotPolicy

    def __call__(self, obs: JointObservation) -> Command:
        batch = obs.batch_size
        return Command(
            self.policy(obs),
            np.full(batch, -1, dtype=np.int64),
            {
                "controller": np.zeros(batch, dtype=np.int8),
                "policy_action": np.full(batch, -1, dtype=np.int64),
                "ldm_value": _nan(batch),
                "delta": _nan(batch),
                "novelty": _nan(batch),
            },
        )
