"""Training the Lyapunov density model G(h, a) on the frozen latent (paper §IV.D, eqs. 10–11).

Reference: K. Kang, P. Gradu, J. J. Choi, M. Janner, C. Tomlin, S. Levine, "Lyapunov density
models: constraining distribution shift in learning-based control", ICML 2022 (ref. [9]).

Labels E = clip(−log p(h, a), E_lo, E_hi) come from the flow once, for every dataset pair
(E_lo/E_hi = min/max of E over the flow's training pairs ∓ ``label_clip_sigmas``·σ). With the
online net G, the Polyak-averaged target net Ḡ and a transition (h, a, h', terminal):

    a*   = argmin_a' G(h', a')                 (double-Q style; ``backup="min"``, the paper's)
           the dataset's next action            (``backup="data"``, SARSA-style)
    B    = E                                  if terminal (collision or goal)
           max{E, Ḡ(h', a*)}                  otherwise (timeouts bootstrap)
           (with gamma < 1, Fisac's form (1 − γ)E + γ·max{E, Ḡ(h', a*)})
    L    = mean (G(h, a) − B)² + β · mean[G(h, a) + logsumexp_a'(−G(h, a'))]   (β = 0.1 [P])

The β term is CQL applied to −G: it lowers G on data actions and raises it on the others,
most on those the min-backup would pick. Warm start: the output bias starts at the mean label
(the label-offset trick: an untrained G sits at a typical label, not at 0 nats), then
``warm_start_steps`` regress G(h, a_data) onto E (plus the β term), so the sticky-upward max
backup starts from G ≈ E; the target net is then copied from the online net. The run-time
threshold is δ = m + kσ with m, σ the flow's statistics of E, stored in the checkpoint.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from crowdlens.config import LDMConfig
from crowdlens.config.train import LDMEnergy
from crowdlens.data.transitions import TransitionArrays
from crowdlens.models.build import build_ldm
from crowdlens.models.ldm import LDMNetwork
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.train.artifacts import EnergyStats, ModelDims, load_flow, load_policy, parent_of
from crowdlens.train.checkpoint import load_module_tensors, module_tensors
from crowdlens.train.features import (
    CHUNK_SIZE,
    batch_indices,
    dataset_latents,
    episode_ranges,
    in_chunks,
    torch_init_scope,
    transition_tensors,
)
from crowdlens.train.flow import dataset_energies
from crowdlens.train.loop import LoopState, Schedule, TrainingRun, TrainResult
from crowdlens.train.sinks import MetricSink, PhaseTimer

# --------------------------------------------------------------------------- functional core


def ldm_targets(
    energy: Tensor,
    terminal: Tensor,
    next_g_online: Tensor | None,
    next_g_target: Tensor,
    gamma: float,
    next_action: Tensor | None = None,
) -> Tensor:
    """Backup targets B (B,) of the LDM.

    Args:
        energy: (B,) labels E(h, a), nats.
        terminal: (B,) bool; terminal rows back up E alone.
        next_g_online: (B, A) online G at h' (selects a* = argmin); None when no row needs the
            argmin (every non-terminal row has a data next action: see :func:`needs_argmin`).
        next_g_target: (B, A) target G at h' (evaluates a*).
        gamma: 1 for the paper's undiscounted backup; < 1 for Fisac's discounted form.
        next_action: (B,) int64 the dataset's next action (SARSA-style backup), −1 where the
            data has none (those rows take the argmin); None: the argmin everywhere (eq. 11).
    """
    if next_g_online is None:
        if next_action is None or needs_argmin(terminal, next_action):
            raise ValueError("next_g_online is needed where a non-terminal row has no data next action")
        best = next_action.clamp(min=0)  # terminal rows' choice is discarded below
    else:
        best = next_g_online.argmin(dim=1)  # (B,)
    if next_action is not None:
        best = torch.where(next_action >= 0, next_action, best)
    backup = torch.maximum(energy, next_g_target.gather(1, best.unsqueeze(1)).squeeze(1))  # (B,)
    if gamma < 1.0:
        backup = (1.0 - gamma) * energy + gamma * backup
    return torch.where(terminal, energy, backup)


def needs_argmin(terminal: Tensor, next_action: Tensor | None) -> bool:
    """Whether a backup of this batch reads argmin_a' G(h', a'): with the min backup always, with
    the data backup only for a non-terminal row without a data next action (a timeout's last step)."""
    return next_action is None or bool(((next_action < 0) & ~terminal).any())


class LDMTerms(NamedTuple):
    """The pieces of the LDM loss of one batch (scalars; ``loss`` carries the gradient)."""

    loss: Tensor
    td_loss: Tensor
    cql_term: Tensor
    g_data: Tensor


def ldm_loss(g: Tensor, action: Tensor, target: Tensor, *, beta: float) -> LDMTerms:
    """Squared backup error plus β·mean[G(h, a_data) + logsumexp(−G(h, ·))] of G values (B, A)."""
    g_data = g.gather(1, action.unsqueeze(1)).squeeze(1)  # (B,)
    td_loss = torch.mean((g_data - target.detach()) ** 2)
    cql = torch.mean(g_data + torch.logsumexp(-g, dim=1))
    return LDMTerms(td_loss + beta * cql, td_loss, cql, g_data.mean())


@torch.no_grad()
def polyak_update(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    """θ̄ ← (1 − τ)·θ̄ + τ·θ, in place."""
    for t, o in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(o, tau)


@dataclass(frozen=True, slots=True)
class LDMStepMetrics:
    """Detached scalar metrics of one LDM step; logged as means over ``log_every`` steps.

    Attributes:
        loss: ``train/ldm/loss``, the total loss.
        td_loss: ``train/ldm/td_loss``, mean squared backup error (the warm start's regression error).
        td_error: ``train/ldm/td_error``, mean |G(h, a_data) − B| (nats).
        cql_term: ``train/ldm/cql_term``, mean[G(h, a_data) + logsumexp(−G)] (unweighted, ≥ 0).
        g_data: ``train/ldm/g_data``, mean G(h, a_data).
        raised: ``train/ldm/raised``, mean B − E (how much the backups raise the label).
        grad_norm: ``train/ldm/grad_norm``, gradient norm before clipping.
    """

    loss: Tensor
    td_loss: Tensor
    td_error: Tensor
    cql_term: Tensor
    g_data: Tensor
    raised: Tensor
    grad_norm: Tensor

    def named(self) -> dict[str, Tensor]:
        """The metrics under their logged names."""
        return {
            "train/ldm/loss": self.loss,
            "train/ldm/td_loss": self.td_loss,
            "train/ldm/td_error": self.td_error,
            "train/ldm/cql_term": self.cql_term,
            "train/ldm/g_data": self.g_data,
            "train/ldm/raised": self.raised,
            "train/ldm/grad_norm": self.grad_norm,
        }


class LDMBatch(NamedTuple):
    """B transitions in latent space: h (B, D), a (B,), E (B,), h' (B, D), terminal (B,), and the
    dataset's next action a' (B,) int64 (−1 where the data has none)."""

    latent: Tensor
    action: Tensor
    energy: Tensor
    next_latent: Tensor
    terminal: Tensor
    next_action: Tensor


def next_data_actions(episode: Tensor, step: Tensor, action: Tensor) -> Tensor:
    """The action each transition's episode took at the next step, (M,) int64; −1 where there is none.

    Args:
        episode: (M,) episode ids.
        step: (M,) step index within the episode.
        action: (M,) action indices.
    """
    key = episode.to(torch.int64) * (int(step.max()) + 2) + step.to(torch.int64)
    order = torch.argsort(key)
    sorted_key = key[order]
    position = torch.searchsorted(sorted_key, key + 1).clamp(max=key.numel() - 1)
    found = sorted_key[position] == key + 1
    return torch.where(found, action[order[position]], torch.full_like(action, -1))


def energy_labels(flow_energy: Tensor, action: Tensor, log_prior: Tensor, kind: LDMEnergy) -> Tensor:
    """The LDM's label before clipping, (M,) nats: the flow's E, or E + log p̂(a) = −log p(h | a)."""
    if kind == "conditional":
        return flow_energy + log_prior[action]
    return flow_energy


def ldm_update(
    net: LDMNetwork,
    target_net: LDMNetwork,
    optimizer: torch.optim.Optimizer,
    batch: LDMBatch,
    cfg: LDMConfig,
    *,
    warm_start: bool,
    timer: PhaseTimer | None = None,
) -> LDMStepMetrics:
    """One gradient step of the LDM (a warm-start step regresses onto E instead of backing up)."""
    timer = timer or PhaseTimer()
    with timer("forward"):
        if warm_start:
            target = batch.energy
        else:
            next_action = batch.next_action if cfg.backup == "data" else None
            with torch.no_grad():
                # The online forward at h' only serves the argmin; most data-backup batches have no
                # row that reads it, and skipping it there leaves every target as it was.
                next_online = net(batch.next_latent) if needs_argmin(batch.terminal, next_action) else None
                target = ldm_targets(batch.energy, batch.terminal, next_online, target_net(batch.next_latent), cfg.gamma, next_action)
        g = net(batch.latent)
        terms = ldm_loss(g, batch.action, target, beta=cfg.beta)
    with timer("backward"):
        optimizer.zero_grad(set_to_none=True)
        terms.loss.backward()
    with timer("optimizer"):
        grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip_norm)
        optimizer.step()
        if not warm_start:
            polyak_update(target_net, net, cfg.tau)
    g_data = g.detach().gather(1, batch.action.unsqueeze(1)).squeeze(1)
    return LDMStepMetrics(
        loss=terms.loss.detach(),
        td_loss=terms.td_loss.detach(),
        td_error=(g_data - target).abs().mean(),
        cql_term=terms.cql_term.detach(),
        g_data=terms.g_data.detach(),
        raised=(target - batch.energy).mean(),
        grad_norm=grad_norm.detach(),
    )


def fallback_shares(g_data: Tensor, stats: EnergyStats, ks: Sequence[float]) -> dict[float, float]:
    """Share of pairs with G(h, a_data) ≥ δ = m + kσ, for each k."""
    return {float(k): float((g_data >= stats.threshold(k)).float().mean()) for k in ks}


# --------------------------------------------------------------------------- the step


class LDMTraining:
    """Warm start (regress G onto E), then max backups with a Polyak target."""

    status_keys: tuple[str, ...] = ("train/ldm/td_error", "train/ldm/g_data")

    def __init__(self, data: LDMBatch, cfg: LDMConfig, *, n_actions: int, seed: int, timer: PhaseTimer) -> None:
        self.data, self.cfg, self.seed, self.timer = data, cfg, seed, timer
        with torch_init_scope(seed):
            self.net = build_ldm(int(data.latent.shape[1]), cfg, n_actions)
        with torch.no_grad():
            self.net.output_layer.bias.fill_(float(data.energy.mean()))
        self.target_net = copy.deepcopy(self.net)
        for p in self.target_net.parameters():
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, fused=True)

    def update(self, step: int) -> Mapping[str, Tensor]:
        if step == self.cfg.warm_start_steps:
            self.target_net.load_state_dict(self.net.state_dict())
        with self.timer("sample"):
            idx = batch_indices(self.seed, step, int(self.data.action.shape[0]), self.cfg.batch_size)
            batch = LDMBatch(*(t[idx] for t in self.data))
        warm = step < self.cfg.warm_start_steps
        return ldm_update(self.net, self.target_net, self.optimizer, batch, self.cfg, warm_start=warm, timer=self.timer).named()

    def log_row(self, step: int, means: dict[str, float]) -> dict[str, float]:
        return means

    def stopped(self) -> bool:
        return False

    def state(self) -> LoopState:
        return LoopState(
            tensors={**module_tensors(self.net, "online."), **module_tensors(self.target_net, "target.")},
            optimizer=self.optimizer.state_dict(),
        )

    def restore(self, state: LoopState) -> None:
        load_module_tensors(self.net, state.tensors, "online.")
        load_module_tensors(self.target_net, state.tensors, "target.")
        self.optimizer.load_state_dict(state.optimizer)


# --------------------------------------------------------------------------- training shell


def train_ldm(
    policy_checkpoint: str | Path,
    flow_checkpoint: str | Path,
    transitions: TransitionArrays,
    cfg: LDMConfig,
    *,
    seed: int,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    dataset_environments: Mapping[str, Mapping[str, Any]] | None = None,
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> TrainResult:
    """Label every dataset pair with the flow, fit G, write ``ldm.safetensors`` and the metrics.

    The metrics table also holds, at the last step: ``final/ldm/td_error`` (mean |G(h, a_data) − B|
    over the dataset, nats), ``final/ldm/g_minus_e`` (mean G(h, a_data) − E),
    ``final/ldm/clipped_label_share``, ``final/ldm/fallback_share_k<k>`` (share of dataset pairs
    with G(h, a_data) ≥ m + kσ) and ``final/ldm/energy_share_k<k>`` (the share with E ≥ m + kσ,
    what the label alone would flag), k formatted ``+0.5``.

    Args:
        policy_checkpoint: the policy whose frozen encoder defines h.
        flow_checkpoint: the flow fitted on that policy's latents (refused otherwise).
        transitions: the offline dataset.
        cfg: hyperparameters.
        seed: root seed.
        out_dir: run directory.
        dataset_hashes: dataset file name → sha256.
        dataset_environments: dataset file name → its simulator config (``LoadedDataset.environments``),
            recorded in the checkpoint.
        resume: continue from the saved state if present.
        progress: progress bar on stderr.
        sinks: extra metric sinks.
        threads: torch threads (None: the free cores).

    Raises:
        CrowdlensError: bad checkpoints (e.g. a flow of another policy), dataset or resume state.
    """
    policy = load_policy(policy_checkpoint)
    flow = load_flow(flow_checkpoint, policy=policy.checkpoint)
    stats = flow.stats
    run = TrainingRun(
        kind="ldm",
        out_dir=out_dir,
        config=cfg,
        seed=seed,
        datasets=dataset_hashes,
        dataset_environments=dataset_environments,
        parents={"policy": parent_of(policy.checkpoint), "flow": parent_of(flow.checkpoint)},
        resume=resume,
        progress=progress,
        sinks=sinks,
        threads=threads,
    )
    with run:
        with run.phase("latents"):
            data = transition_tensors(transitions, policy.config.gamma)
            latents = dataset_latents(policy.net, data.obs, data.mask)
            next_latents = dataset_latents(policy.net, data.next_obs, data.next_mask)
        with run.phase("labels"):
            raw = energy_labels(dataset_energies(flow.flow, latents, data.action), data.action, flow.flow.log_prior, cfg.energy)
        if cfg.energy != "joint":
            # δ = m + kσ must be in the units of the label G is trained on: the statistics of this E
            # (over every dataset pair; the flow's are over its training split).
            stats = EnergyStats.of(raw)
        lo = stats.e_min - cfg.label_clip_sigmas * stats.sigma
        hi = stats.e_max + cfg.label_clip_sigmas * stats.sigma
        energy = raw.clamp(lo, hi)
        clipped_share = float(((raw < lo) | (raw > hi)).float().mean())
        next_action = next_data_actions(torch.from_numpy(transitions.episode), torch.from_numpy(transitions.step), data.action)
        batch = LDMBatch(latents, data.action, energy, next_latents, data.terminal, next_action)
        algo = LDMTraining(batch, cfg, n_actions=N_ACTIONS, seed=seed, timer=run.timer)
        steps = run.fit(algo, Schedule(cfg.total_steps, cfg.log_every, cfg.checkpoint_every))
        net = algo.net.eval()

        with run.phase("final_eval"):
            index = torch.arange(len(data))
            g_all = in_chunks(lambda idx: net(latents[idx]), index, CHUNK_SIZE)
            g_next = in_chunks(lambda idx: net(next_latents[idx]), index, CHUNK_SIZE)
            g_data = g_all.gather(1, data.action.unsqueeze(1)).squeeze(1)
            target = ldm_targets(energy, data.terminal, g_next, g_next, cfg.gamma, next_action if cfg.backup == "data" else None)
            shares = fallback_shares(g_data, stats, cfg.threshold_ks)
            e_shares = {float(k): float((energy >= stats.threshold(k)).float().mean()) for k in cfg.threshold_ks}
        final: dict[str, float] = {
            "final/ldm/td_error": float((g_data - target).abs().mean()),
            "final/ldm/g_minus_e": float((g_data - energy).mean()),
            "final/ldm/clipped_label_share": clipped_share,
            **{f"final/ldm/fallback_share_k{k:+g}": v for k, v in shares.items()},
            **{f"final/ldm/energy_share_k{k:+g}": v for k, v in e_shares.items()},
        }
        run.log.write(steps, final)
        meta = run.describe(
            model=ModelDims(latent_dim=int(latents.shape[1]), n_actions=N_ACTIONS, encoder=policy.encoder),
            steps=steps,
            dataset_episode_seeds=episode_ranges(data.episode),
            final_metrics=final,
            energy=stats,
            label_clip=(lo, hi),
        )
        keys = ("final/ldm/td_error", "final/ldm/g_minus_e", *(f"final/ldm/fallback_share_k{k:+g}" for k in cfg.threshold_ks))
        return run.finish(module_tensors(net, "ldm."), meta, summary_keys=keys)
