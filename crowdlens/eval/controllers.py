"""The evaluated controllers, batched: observations → a ``Command`` with its per-step trace.

* ``LearnedController`` with one Q-network: greedy on Q (``cql``); with an ``LDMGate``: eq. 9 —
  if G(h_t, π(s_t)) ≥ δ the fallback's action is executed instead of π(s_t) (``cql-ldm``).
* ``LearnedController`` with an ``LDMFilter``: the best-Q action among those with G(h, a) < δ;
  the fallback acts only when no action qualifies (``cql-ldm-filter``; the filter of the LDM
  authors' code [LDM2], over the 81 discrete actions).
* ``LearnedController`` with several Q-networks: the ensemble's mean-advantage action
  (``cql-esm``, ``crowdlens.models.ensemble``); with a ``NoveltyGate``: the fallback acts when
  the novelty reaches the threshold (``cql-esm-ne``, ThriftyDAgger-style).

Every learned controller makes one batched call per step (``DecisionModule``: the networks and
the decision rule); a single state, as a robot decides, goes through that call's TorchScript
trace (``crowdlens.models.traced``: the same numbers, without Python's per-module overhead). The trace of each step
holds the controller in charge, the policy's proposal (its unconstrained argmax), G of that
proposal, δ, the novelty (NaN when unused), the filter's number of admissible actions (−1
without a filter), and optionally the latent h. Which method builds which controller: ``crowdlens.eval.methods``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from crowdlens.eval.records import Controller
from crowdlens.models.ensemble import ensemble_choice
from crowdlens.models.inputs import ego_tensor
from crowdlens.models.ldm import LDMNetwork
from crowdlens.models.q_network import QNetwork
from crowdlens.models.traced import trace_unpadded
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


_FALLBACK, _POLICY = np.int8(Controller.FALLBACK), np.int8(Controller.POLICY)  # numpy scalars: np.where is slow on enums


class Decision(NamedTuple):
    """One step's decision over a batch of B states, as tensors.

    Attributes:
        latent: (B, L) the first policy's latent h.
        proposal: (B,) the policy's unconstrained choice (the ensemble's mean-advantage action).
        chosen: (B,) the action executed unless the fallback takes over (the filter's best admissible one).
        fires: (B,) bool, the fallback takes over.
        ldm_value: (B,) float64 G(h, proposal) in nats (NaN without an LDM).
        admissible: (B,) int16 the filter's number of admissible actions (−1 without a filter).
        novelty: (B,) float64 the ensemble's novelty (NaN with one policy).
    """

    latent: Tensor
    proposal: Tensor
    chosen: Tensor
    fires: Tensor
    ldm_value: Tensor
    admissible: Tensor
    novelty: Tensor


class DecisionModule(nn.Module):
    """The networks and the decision rule of a learned controller in one forward (one TorchScript trace)."""

    def __init__(self, policies: Sequence[QNetwork], gate: LDMGate | LDMFilter | NoveltyGate | None) -> None:
        super().__init__()
        self.policies = nn.ModuleList(policies)
        self.ldm = gate.network if isinstance(gate, LDMGate | LDMFilter) else None
        self.rule = "filter" if isinstance(gate, LDMFilter) else "gate" if gate is not None else "none"
        self.threshold = gate.delta if isinstance(gate, LDMGate | LDMFilter) else gate.threshold if gate is not None else math.nan

    def forward(self, ego: Tensor, mask: Tensor) -> Decision:
        """The decision for ego rows (B, N, 13) with ``mask`` (B, N)."""
        outputs = [policy(ego, mask) for policy in self.policies]
        latent = outputs[0].latent
        nan = torch.full((latent.shape[0],), math.nan, dtype=torch.float64)
        admissible = torch.full((latent.shape[0],), -1, dtype=torch.int16)
        if len(outputs) > 1:
            proposal, novelty = ensemble_choice(torch.stack([out.q for out in outputs]))  # members' Q: (K, B, 81)
            fires = novelty >= self.threshold if self.rule == "gate" else torch.zeros_like(proposal, dtype=torch.bool)
            return Decision(latent, proposal, proposal, fires, nan, admissible, novelty.double())
        q = outputs[0].q
        proposal = q.argmax(dim=1)
        if self.ldm is None:
            return Decision(latent, proposal, proposal, torch.zeros_like(proposal, dtype=torch.bool), nan, admissible, nan)
        g_all = self.ldm(latent)  # (B, 81)
        g = g_all.gather(1, proposal[:, None])[:, 0]
        if self.rule == "gate":
            return Decision(latent, proposal, proposal, g >= self.threshold, g.double(), admissible, nan)
        allowed = g_all < self.threshold
        counts = allowed.sum(dim=1)
        chosen = q.masked_fill(~allowed, -torch.inf).argmax(dim=1)
        return Decision(latent, proposal, chosen, counts == 0, g.double(), counts.to(torch.int16), nan)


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
    decide: DecisionModule = field(init=False, repr=False)
    _traced: torch.jit.ScriptModule | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        if self.gate is not None and self.fallback is None:
            raise ValueError("a gated controller needs a fallback policy")
        if isinstance(self.gate, LDMGate | LDMFilter) and len(self.policies) != 1:
            raise ValueError("the LDM gate works on one policy's latent")
        if isinstance(self.gate, NoveltyGate) and len(self.policies) < 2:
            raise ValueError("the novelty gate needs an ensemble")
        decide = DecisionModule(self.policies, self.gate)
        object.__setattr__(self, "decide", decide)  # derived once; the dataclass stays frozen

    @property
    def traced(self) -> torch.jit.ScriptModule:
        """The frozen trace of ``decide``, built at the first single-state decision: it takes 50–160 ms
        (one policy to an ensemble), which a batched rollout or a calibration point never needs."""
        if self._traced is None:
            object.__setattr__(self, "_traced", trace_unpadded(self.decide))
        assert self._traced is not None
        return self._traced

    @torch.inference_mode()
    def __call__(self, obs: JointObservation) -> Command:
        ego, mask = observation_tensors(obs)
        # The trace pays off where Python's overhead dominates, one state (which never has padding).
        single = obs.batch_size == 1 and bool(obs.human_mask.all())
        decision = Decision(*self.traced(ego, mask)) if single else self.decide(ego, mask)
        policy_action = decision.proposal.numpy().astype(np.int64)
        action = decision.chosen.numpy().astype(np.int64)
        fallback_mask = decision.fires.numpy()
        # The networks choose goal-frame actions (see crowdlens.sim.actions); the robot executes world velocities.
        velocity = goal_frame_velocities(action, v_pref(obs.robot), goal_heading(obs.robot))
        if fallback_mask.any():
            assert self.fallback is not None
            velocity[fallback_mask] = self.fallback(obs.rows(fallback_mask))  # its rows do not depend on the others
            action[fallback_mask] = -1
        trace: dict[str, NDArray[np.generic]] = {
            "controller": np.where(fallback_mask, _FALLBACK, _POLICY),
            "policy_action": policy_action,
            "ldm_value": decision.ldm_value.numpy(),
            "delta": np.full(obs.batch_size, self.decide.threshold if self.decide.ldm is not None else np.nan),
            "novelty": decision.novelty.numpy(),
            "admissible": decision.admissible.numpy(),
        }
        if self.keep_latents:
            trace["latent"] = decision.latent.numpy().astype(np.float32)
        return Command(velocity, action, trace)
