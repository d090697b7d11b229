"""The evaluated controllers, batched: observations → a ``Command`` with its per-step trace.

* ``LearnedController`` with one Q-network: greedy on Q (``cql``); with an ``LDMGate``: eq. 9 —
  if G(h_t, π(s_t)) ≥ δ the fallback's action is executed instead of π(s_t) (``cql-ldm``).
* ``LearnedController`` with an ``LDMFilter``: the best-Q action among those with G(h, a) < δ;
  the fallback acts only when no action qualifies (``cql-ldm-filter``; the filter of the LDM
  authors' code [LDM2], over the 81 discrete actions).
* ``LearnedController`` with several Q-networks: the ensemble's mean-advantage action
  (``cql-esm``, ``crowdlens.models.ensemble``); with a ``NoveltyGate``: the fallback acts when
  the novelty reaches the threshold (``cql-esm-ne``, ThriftyDAgger-style).
* ``RuleController``: a rule-based policy always in charge (``force``, ``orca``).

Every learned controller makes one batched network call per step. The trace of each step
holds the controller in charge, the policy's proposal (its unconstrained argmax), G of that
proposal, δ, the novelty (NaN when unused), the filter's number of admissible actions (−1
without a filter), and optionally the latent h. Which method builds which controller: ``crowdlens.eval.methods``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from crowdlens.eval.records import Controller
from crowdlens.models.ensemble import ensemble_choice
from crowdlens.models.inputs import ego_tensor
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.sim.actions import goal_frame_velocities
from crowdlens.sim.observe import JointObservation, goal_heading, v_pref
from crowdlens.sim.policies import RobotPolicy
from crowdlens.sim.rollout import Command


def observation_tensors(obs: JointObservation) -> tuple[Tensor, Tensor]:
    """Ego rows (B, N, 13) float32 with padding rows zeroed, and the mask (B, N) bool."""
    return ego_tensor(obs.robot, obs.humans, obs.human_mask), torch.from_numpy(obs.human_mask)


@dataclass(frozen=True, slots=True)
class LDMGate:
    """The LDM risk detector: fires when G(h, a) ≥ δ (nats)."""

    network: LDMNetwork
    delta: float


@dataclass(frozen=True, slots=True)
class LDMFilter:
    """The LDM action filter: admits the actions with G(h, a) < δ (nats); fires when none is admitted."""

    network: LDMNetwork
    delta: float


@dataclass(frozen=True, slots=True)
class NoveltyGate:
    """The ensemble-novelty gate: fires when the novelty reaches ``threshold``."""

    threshold: float


def _nan(batch: int) -> NDArray[np.float64]:
    return np.full(batch, np.nan)


@dataclass(frozen=True, slots=True)
class LearnedController:
    """A policy or an ensemble of Q-networks, optionally gated onto a fallback.

    Attributes:
        policies: one Q-network, or the ensemble's members.
        fallback: the risk-avoiding policy (social force); needed with a gate.
        gate: an ``LDMGate`` or ``LDMFilter`` (one policy), a ``NoveltyGate`` (an ensemble), or None.
        keep_latents: add the first policy's latent h to the trace (``latent``).
    """

    policies: Sequence[QNetwork]
    fallback: RobotPolicy | None = None
    gate: LDMGate | LDMFilter | NoveltyGate | None = None
    keep_latents: bool = False

    def __post_init__(self) -> None:
        if self.gate is not None and self.fallback is None:
            raise ValueError("a gated controller needs a fallback policy")
        if isinstance(self.gate, LDMGate | LDMFilter) and len(self.policies) != 1:
            raise ValueError("the LDM gate works on one policy's latent")
        if isinstance(self.gate, NoveltyGate) and len(self.policies) < 2:
            raise ValueError("the novelty gate needs an ensemble")

    @torch.inference_mode()
    def __call__(self, obs: JointObservation) -> Command:
        ego, mask = observation_tensors(obs)
        batch = obs.batch_size
        ldm_value, delta, novelty = _nan(batch), _nan(batch), _nan(batch)
        admissible = np.full(batch, -1, dtype=np.int16)
        fires = torch.zeros(batch, dtype=torch.bool)
        if len(self.policies) == 1:
            out = self.policies[0](ego, mask)
            latent = out.latent
            proposal = out.q.argmax(dim=1)
            chosen = proposal
            if isinstance(self.gate, LDMGate | LDMFilter):
                g_all = self.gate.network(latent)  # (B, 81)
                g = g_all.gather(1, proposal[:, None])[:, 0]
                ldm_value = g.double().numpy()
                delta = np.full(batch, self.gate.delta)
                if isinstance(self.gate, LDMGate):
                    fires = g >= self.gate.delta
                else:
                    allowed = g_all < self.gate.delta
                    counts = allowed.sum(dim=1)
                    fires = counts == 0
                    chosen = out.q.masked_fill(~allowed, -torch.inf).argmax(dim=1)
                    admissible = counts.numpy().astype(np.int16)
        else:
            outs = [policy(ego, mask) for policy in self.policies]
            latent = outs[0].latent
            proposal, spread = ensemble_choice(torch.stack([o.q for o in outs]))  # members' Q: (K, B, 81)
            chosen = proposal
            novelty = spread.double().numpy()
            if isinstance(self.gate, NoveltyGate):
                fires = spread >= self.gate.threshold
        policy_action = proposal.numpy().astype(np.int64)
        action = chosen.numpy().astype(np.int64)
        fallback_mask = fires.numpy()
        # The networks choose goal-frame actions (see crowdlens.sim.actions); the robot executes world velocities.
        velocity = goal_frame_velocities(action, v_pref(obs.robot), goal_heading(obs.robot))
        if fallback_mask.any():
            assert self.fallback is not None
            velocity[fallback_mask] = self.fallback(obs)[fallback_mask]
            action[fallback_mask] = -1
        trace: dict[str, NDArray[np.generic]] = {
            "controller": np.where(fallback_mask, Controller.FALLBACK, Controller.POLICY).astype(np.int8),
            "policy_action": policy_action,
            "ldm_value": ldm_value,
            "delta": delta,
            "novelty": novelty,
            "admissible": admissible,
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
                "admissible": np.full(batch, -1, dtype=np.int16),
            },
        )
