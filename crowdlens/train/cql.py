"""Discrete conservative Q-learning of the navigation DQN (paper §IV.C, eq. 6).

Reference: A. Kumar, A. Zhou, G. Tucker, S. Levine, "Conservative Q-learning for offline
reinforcement learning", NeurIPS 2020 (CQL(H)); discrete form as in d3rlpy's DiscreteCQL.

For a batch of transitions (s, a, r, s', terminal) with per-step discount γ_s = γ^(dt·v_pref):

    a*     = argmax_a' Q_θ(s', a')                                  (online net: Double DQN)
    y      = r + γ_s · Q_θ̄(s', a*) · (1 − terminal)                 (target net θ̄; timeouts bootstrap)
    L_td   = mean Huber_δ(Q_θ(s, a) − y)
    gap    = mean[logsumexp_a Q_θ(s, a) − Q_θ(s, a_data)]           (≥ 0)
    loss   = L_td + α · gap                                          (α = 0.3; the paper: 0.1)

The paper writes E_{a∼π} inside the conservative term; CQL(H) and every reference
implementation use the dataset action, and so does this module. The target net is a hard copy
of the online net every ``target_update_interval`` steps. Because it is frozen in between,
Q_θ̄(s', ·) is evaluated for the whole dataset once per copy (a table gathered per batch), which
is exact and cheaper than a target forward pass per step.
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from crowdlens.config import CQLConfig, EncoderKind
from crowdlens.data.transitions import TransitionArrays
from crowdlens.errors import CrowdlensError
from crowdlens.models.build import build_q_network
from crowdlens.models.ensemble import ensemble_choice
from crowdlens.models.inputs import HUMAN_DIM
from crowdlens.models.q_network import QNetwork
from crowdlens.sim.observe import SELF_DIM
from crowdlens.train.artifacts import LoadedPolicy, Member, ModelDims, load_policy, parent_of, trained_otherwise
from crowdlens.train.checkpoint import load_module_tensors, module_tensors
from crowdlens.train.features import (
    CHUNK_SIZE,
    TransitionTensors,
    batch_indices,
    dataset_q_values,
    episode_ranges,
    torch_init_scope,
    transition_tensors,
)
from crowdlens.train.loop import LoopState, Schedule, TrainingRun, TrainResult
from crowdlens.train.resources import torch_threads
from crowdlens.train.sinks import MetricSink, PhaseTimer

NOVELTY_QUANTILES = np.arange(101) / 100
"""Quantiles of the ensemble's novelty over the training states stored in its checkpoint."""


# --------------------------------------------------------------------------- functional core


class CQLTerms(NamedTuple):
    """The pieces of the CQL loss of one batch (scalars; ``loss`` carries the gradient)."""

    loss: Tensor
    td_loss: Tensor
    gap: Tensor
    q_data: Tensor
    logsumexp: Tensor


def double_dqn_targets(reward: Tensor, discount: Tensor, terminal: Tensor, next_q_online: Tensor, next_q_target: Tensor) -> Tensor:
    """TD targets y (B,) = r + γ_s · Q_targ(s', argmax_a' Q_online(s', a')) · (1 − terminal).

    Args:
        reward: (B,) rewards.
        discount: (B,) per-step discounts γ^(dt·v_pref).
        terminal: (B,) bool; True rows do not bootstrap (timeouts must be False here).
        next_q_online: (B, A) online Q at s' (selects the action).
        next_q_target: (B, A) target Q at s' (evaluates it).
    """
    best = next_q_online.argmax(dim=1, keepdim=True)  # (B, 1)
    bootstrap = next_q_target.gather(1, best).squeeze(1)  # (B,)
    # where, not multiply: a terminal row's s' may be arbitrary, and 0·inf is NaN.
    return reward + discount * torch.where(terminal, torch.zeros_like(bootstrap), bootstrap)


def cql_loss(q: Tensor, action: Tensor, target: Tensor, *, alpha: float, huber_delta: float) -> CQLTerms:
    """CQL(H) loss of Q-values ``q`` (B, A) at data actions ``action`` (B,) against ``target`` (B,)."""
    q_data = q.gather(1, action.unsqueeze(1)).squeeze(1)  # (B,)
    logsumexp = torch.logsumexp(q, dim=1)  # (B,)
    td_loss = F.smooth_l1_loss(q_data, target.detach(), beta=huber_delta)
    gap = (logsumexp - q_data).mean()
    return CQLTerms(td_loss + alpha * gap, td_loss, gap, q_data.mean(), logsumexp.mean())


@dataclass(frozen=True, slots=True)
class CQLStepMetrics:
    """Detached scalar metrics of one CQL step; logged as means over ``log_every`` steps.

    Attributes:
        loss: ``train/cql/loss``, the total loss L_td + α·gap.
        td_loss: ``train/cql/td_loss``, the Huber TD loss.
        cql_term: ``train/cql/cql_term``, α·gap, the conservative term's share of the loss.
        q_data: ``train/cql/q_data``, mean Q(s, a_data).
        logsumexp: ``train/cql/logsumexp``, mean logsumexp_a Q(s, a).
        gap: ``train/cql/gap``, logsumexp − q_data, unweighted (shrinks as Q concentrates on the
            data actions).
        q_max: ``train/cql/q_max``, mean max_a Q(s, a).
        target: ``train/cql/target``, mean TD target y.
        grad_norm: ``train/cql/grad_norm``, the gradient norm before clipping.
    """

    loss: Tensor
    td_loss: Tensor
    cql_term: Tensor
    q_data: Tensor
    logsumexp: Tensor
    gap: Tensor
    q_max: Tensor
    target: Tensor
    grad_norm: Tensor

    def named(self) -> dict[str, Tensor]:
        """The metrics under their logged names."""
        return {f"train/cql/{f.name}": getattr(self, f.name) for f in dataclasses.fields(self)}


def cql_update(
    net: QNetwork,
    optimizer: torch.optim.Optimizer,
    batch: TransitionTensors,
    next_q_target: Tensor,
    cfg: CQLConfig,
    timer: PhaseTimer | None = None,
) -> CQLStepMetrics:
    """One gradient step of CQL on ``batch``; returns its detached scalar metrics.

    Args:
        net: the online network (updated in place).
        optimizer: its optimizer.
        batch: B transitions.
        next_q_target: (B, A) the target network's Q at the batch's next states.
        cfg: loss weights and clip.
        timer: optional phase timer (forward / backward / optimizer).
    """
    timer = timer or PhaseTimer()
    with timer("forward"):
        with torch.no_grad():
            next_q_online = net.q_values(batch.next_obs, batch.next_mask)
            target = double_dqn_targets(batch.reward, batch.discount, batch.terminal, next_q_online, next_q_target)
        q = net.q_values(batch.obs, batch.mask)
        terms = cql_loss(q, batch.action, target, alpha=cfg.alpha, huber_delta=cfg.huber_delta)
    with timer("backward"):
        optimizer.zero_grad(set_to_none=True)
        terms.loss.backward()
    with timer("optimizer"):
        grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip_norm)
        optimizer.step()
    return CQLStepMetrics(
        loss=terms.loss.detach(),
        td_loss=terms.td_loss.detach(),
        cql_term=(cfg.alpha * terms.gap).detach(),
        q_data=terms.q_data.detach(),
        logsumexp=terms.logsumexp.detach(),
        gap=terms.gap.detach(),
        q_max=q.detach().max(dim=1).values.mean(),
        target=target.mean(),
        grad_norm=grad_norm.detach(),
    )


# --------------------------------------------------------------------------- the step


class CQLTraining:
    """K DQNs trained with CQL in lockstep: one policy (K = 1) or an ensemble.

    Member k has its own initialisation (``torch_init_scope(seeds[k])``), its own batches
    (``batch_indices(seeds[k], step, …)``), optimizer and target network, so it is the policy a
    K = 1 run with that seed trains. The target net is a hard copy every
    ``target_update_interval`` steps; its Q at every next state of the dataset is tabled once
    per copy. Metrics are ``train/cql/<name>`` (K = 1) or ``train/cql/member<k>/<name>``.

    With ``workers`` > 1 the members are split into that many groups, each stepped by its own
    Python thread (torch releases the GIL inside its kernels, so the groups use separate cores);
    the caller runs the step with one torch thread, so each member computes exactly what it
    computes alone with one thread. Use it as a context manager (it owns the thread pool).
    """

    status_keys: tuple[str, ...] = ("train/cql/td_loss", "train/cql/gap", "train/cql/q_data")

    def __init__(
        self, data: TransitionTensors, cfg: CQLConfig, *, encoder: str, seeds: Sequence[int], timer: PhaseTimer, workers: int = 1
    ) -> None:
        self.data, self.cfg, self.seeds, self.timer = data, cfg, tuple(seeds), timer
        self.nets: list[QNetwork] = []
        self.targets: list[QNetwork] = []
        self.optimizers: list[torch.optim.Optimizer] = []
        for seed in self.seeds:
            with torch_init_scope(seed):
                net = build_q_network(encoder, cfg)
            target = copy.deepcopy(net)
            for p in target.parameters():
                p.requires_grad_(False)
            self.nets.append(net)
            self.targets.append(target)
            self.optimizers.append(torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True))
        self.tables: list[Tensor | None] = [None] * len(self.seeds)
        if len(self.seeds) > 1:
            self.status_keys = tuple(f"train/cql/member0/{k.rsplit('/', 1)[-1]}" for k in CQLTraining.status_keys)
        workers = max(1, min(workers, len(self.seeds)))
        self.groups = [list(range(len(self.seeds)))[g::workers] for g in range(workers)]
        self.timers = [PhaseTimer() for _ in self.groups]
        # torch's thread count is per OS thread (OpenMP): set it in each worker, not only here.
        self.pool = (
            concurrent.futures.ThreadPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,)) if workers > 1 else None
        )

    def __enter__(self) -> CQLTraining:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        for timer in self.timers:
            self.timer.absorb(timer)

    def _names(self, k: int, metrics: CQLStepMetrics) -> dict[str, Tensor]:
        named = metrics.named()
        if len(self.seeds) == 1:
            return named
        return {name.replace("train/cql/", f"train/cql/member{k}/"): value for name, value in named.items()}

    def _update_members(self, members: Sequence[int], step: int, timer: PhaseTimer) -> dict[str, Tensor]:
        interval, n = self.cfg.target_update_interval, len(self.data)
        out: dict[str, Tensor] = {}
        for k in members:
            net, target, optimizer = self.nets[k], self.targets[k], self.optimizers[k]
            if step % interval == 0 or self.tables[k] is None:
                with timer("target_table"):
                    if step % interval == 0:
                        target.load_state_dict(net.state_dict())
                    self.tables[k] = dataset_q_values(target, self.data.next_obs, self.data.next_mask)
            table = self.tables[k]
            assert table is not None
            with timer("sample"):
                idx = batch_indices(self.seeds[k], step, n, self.cfg.batch_size)
                batch = self.data.take(idx)
            out.update(self._names(k, cql_update(net, optimizer, batch, table[idx], self.cfg, timer)))
        return out

    def update(self, step: int) -> Mapping[str, Tensor]:
        if self.pool is None:
            return self._update_members(self.groups[0], step, self.timers[0])
        futures = [self.pool.submit(self._update_members, g, step, t) for g, t in zip(self.groups, self.timers, strict=True)]
        out: dict[str, Tensor] = {}
        for future in futures:
            out.update(future.result())
        # one row per step in member order, whatever thread finished first
        return {name: out[name] for k in range(len(self.seeds)) for name in out if name.startswith(f"train/cql/member{k}/")}

    def log_row(self, step: int, means: dict[str, float]) -> dict[str, float]:
        return means

    def stopped(self) -> bool:
        return False

    def state(self) -> LoopState:
        tensors: dict[str, Tensor] = {}
        for k, (net, target) in enumerate(zip(self.nets, self.targets, strict=True)):
            tensors.update(module_tensors(net, f"m{k}.online."))
            tensors.update(module_tensors(target, f"m{k}.target."))
        return LoopState(tensors=tensors, optimizer={f"m{k}": o.state_dict() for k, o in enumerate(self.optimizers)})

    def restore(self, state: LoopState) -> None:
        for k, (net, target, optimizer) in enumerate(zip(self.nets, self.targets, self.optimizers, strict=True)):
            load_module_tensors(net, state.tensors, f"m{k}.online.")
            load_module_tensors(target, state.tensors, f"m{k}.target.")
            optimizer.load_state_dict(state.optimizer[f"m{k}"])


def final_diagnostics(net: QNetwork, data: TransitionTensors) -> dict[str, float]:
    """Whole-dataset diagnostics of a trained policy.

    ``final/agreement``: share of states whose greedy action is the data action;
    ``final/q_data``, ``final/q_max``: mean Q at the data / greedy action.
    """
    q_all = dataset_q_values(net, data.obs, data.mask)
    q_data = q_all.gather(1, data.action.unsqueeze(1)).squeeze(1)
    return {
        "final/agreement": float((q_all.argmax(dim=1) == data.action).float().mean()),
        "final/q_data": float(q_data.mean()),
        "final/q_max": float(q_all.max(dim=1).values.mean()),
    }


def dataset_novelty(members: Sequence[QNetwork], data: TransitionTensors) -> Tensor:
    """The ensemble's novelty (M,) at every dataset state (``crowdlens.models.ensemble``)."""
    spreads = []
    with torch.inference_mode():
        for start in range(0, len(data), CHUNK_SIZE):
            obs, mask = data.obs[start : start + CHUNK_SIZE], data.mask[start : start + CHUNK_SIZE]
            _, spread = ensemble_choice(torch.stack([m(obs, mask).q for m in members]))
            spreads.append(spread)
    return torch.cat(spreads)


# --------------------------------------------------------------------------- training shell


def _dims(net: QNetwork, encoder: str) -> ModelDims:
    return ModelDims(encoder=encoder, self_dim=SELF_DIM, human_dim=HUMAN_DIM, n_actions=net.n_actions, latent_dim=net.latent_dim)


def train_policy(
    transitions: TransitionArrays,
    cfg: CQLConfig,
    *,
    encoder: EncoderKind,
    seed: int,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    dataset_environments: Mapping[str, Mapping[str, Any]] | None = None,
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> TrainResult:
    """Train one DQN with CQL and write ``policy.safetensors``, ``metrics.parquet`` and ``train.rrd``.

    Args:
        transitions: the offline dataset (world frame).
        cfg: hyperparameters.
        encoder: ``sarl`` or ``gcn``.
        seed: root seed (initialisation and batches derive from it).
        out_dir: run directory (created).
        dataset_hashes: dataset file name → sha256, recorded in the checkpoint.
        dataset_environments: dataset file name → its simulator config (``LoadedDataset.environments``),
            recorded in the checkpoint.
        resume: continue from the saved state if present (same config, seed and data).
        progress: show a progress bar on stderr.
        sinks: extra metric sinks (the parquet and rerun sinks are always attached).
        threads: torch threads (None: the cores no other crowdlens training holds).

    Raises:
        CrowdlensError: bad dataset, or a resume state of another run.
    """
    run = TrainingRun(
        kind="policy",
        out_dir=out_dir,
        config=cfg,
        seed=seed,
        datasets=dataset_hashes,
        dataset_environments=dataset_environments,
        resume=resume,
        progress=progress,
        sinks=sinks,
        threads=threads,
        label=f"cql {encoder} s{seed}",
        identity={"encoder": encoder},
    )
    with run:
        with run.phase("tensors"):
            data = transition_tensors(transitions, cfg.gamma)
        with CQLTraining(data, cfg, encoder=encoder, seeds=[seed], timer=run.timer) as algo:
            steps = run.fit(algo, Schedule(cfg.n_steps, cfg.log_every, cfg.checkpoint_every))
        net = algo.nets[0].eval()
        with run.phase("final_eval"):
            final = {**run.log.last, **final_diagnostics(net, data)}
        meta = run.describe(model=_dims(net, encoder), steps=steps, dataset_episode_seeds=episode_ranges(data.episode), final_metrics=final)
        keys = ("train/cql/td_loss", "train/cql/cql_term", "train/cql/q_data", "train/cql/gap", "final/agreement")
        return run.finish(module_tensors(net, "q."), meta, summary_keys=keys)


def train_ensemble(
    transitions: TransitionArrays,
    cfg: CQLConfig,
    *,
    encoder: EncoderKind,
    seed: int,
    members: int,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    dataset_environments: Mapping[str, Mapping[str, Any]] | None = None,
    first_member: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> TrainResult:
    """Train an ensemble of ``members`` policies into ``ensemble.safetensors``.

    The trained members use seeds seed, seed + 1, …; they train together (``CQLTraining``) and
    member k is the policy ``train_policy`` trains with its seed. With ``first_member`` (a policy
    checkpoint trained on the same data with the same encoder and hyperparameters) that policy
    is member 0 as it is and only the other ``members`` − 1 train: each member is an independent
    draw of the same training either way, and the trained policy is not trained twice. The
    checkpoint holds the weights under the prefixes ``member<k>.``, the reused policy as its
    ``member0`` parent, and the quantiles of the ensemble's novelty over the training states
    (ESM-NE thresholds).

    Args:
        members: ensemble size (the paper: 4).
        first_member: a trained policy to use as member 0, or None.
        other arguments: as in ``train_policy``.

    Raises:
        CrowdlensError: bad dataset or resume state, or a ``first_member`` trained otherwise.
        ValueError: ``members`` < 1, or < 2 with ``first_member``.
    """
    if members < (2 if first_member is not None else 1):
        raise ValueError("an ensemble needs at least one member to train")
    reused = None if first_member is None else _reusable_policy(first_member, cfg, encoder, dataset_hashes)
    seeds = [seed + k for k in range(members - (reused is not None))]
    run = TrainingRun(
        kind="ensemble",
        out_dir=out_dir,
        config=cfg,
        seed=seed,
        datasets=dataset_hashes,
        dataset_environments=dataset_environments,
        parents={} if reused is None else {"member0": parent_of(reused.checkpoint)},
        resume=resume,
        progress=progress,
        sinks=sinks,
        threads=threads,
        label=f"cql {encoder} ensemble ×{members}",
        identity={"encoder": encoder, "members": members},
    )
    with run:
        with run.phase("tensors"):
            data = transition_tensors(transitions, cfg.gamma)
        # Members on parallel Python threads with one torch thread each: a member's numbers are
        # the same however many cores are free (and equal to train_policy with threads=1).
        with torch_threads(1), CQLTraining(data, cfg, encoder=encoder, seeds=seeds, timer=run.timer, workers=run.threads) as algo:
            steps = run.fit(algo, Schedule(cfg.n_steps, cfg.log_every, cfg.checkpoint_every))
        nets = [net.eval() for net in algo.nets]
        member_seeds = list(seeds)
        if reused is not None:
            nets.insert(0, reused.net)
            member_seeds.insert(0, reused.meta.seed)
        with run.phase("final_eval"):
            per_member = [final_diagnostics(net, data) for net in nets]
            novelty = dataset_novelty(nets, data).numpy()
            quantiles = tuple(float(v) for v in np.quantile(novelty, NOVELTY_QUANTILES))
        final = {key: float(np.mean([m[key] for m in per_member])) for key in per_member[0]}
        meta = run.describe(
            model=_dims(nets[0], encoder),
            steps=steps,
            dataset_episode_seeds=episode_ranges(data.episode),
            final_metrics={**run.log.last, **final},
            members=tuple(Member(seed=s, final_metrics=m) for s, m in zip(member_seeds, per_member, strict=True)),
            novelty_quantiles=quantiles,
        )
        tensors: dict[str, Tensor] = {}
        for k, net in enumerate(nets):
            tensors.update(module_tensors(net, f"member{k}."))
        return run.finish(tensors, meta, summary_keys=("final/agreement", "final/q_data"))


def _reusable_policy(path: str | Path, cfg: CQLConfig, encoder: str, dataset_hashes: Mapping[str, str]) -> LoadedPolicy:
    """The policy at ``path`` if it is what this ensemble would train (encoder, hyperparameters, data).

    Raises:
        CrowdlensError: it was trained otherwise.
    """
    policy = load_policy(path)
    reason = trained_otherwise(policy.meta, cfg, encoder=encoder, datasets=dataset_hashes)
    if reason is not None:
        raise CrowdlensError(
            f"{policy.checkpoint.path} was trained with other {reason} than this ensemble "
            f"(a {policy.encoder} policy); give the policy trained on this --dataset with the same --encoder and --set options"
        )
    return policy
