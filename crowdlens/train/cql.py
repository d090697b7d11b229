"""Discrete conservative Q-learning of the navigation DQN (paper §IV.C, eq. 6).

Reference: A. Kumar, A. Zhou, G. Tucker, S. Levine, "Conservative Q-learning for offline
reinforcement learning", NeurIPS 2020 (CQL(H)); discrete form as in d3rlpy's DiscreteCQL.

For a batch of transitions (s, a, r, s', terminal) with per-step discount γ_s = γ^(dt·v_pref):

    a*     = argmax_a' Q_θ(s', a')                                  (online net: Double DQN)
    y      = r + γ_s · Q_θ̄(s', a*) · (1 − terminal)                 (target net θ̄; timeouts bootstrap)
    L_td   = mean Huber_δ(Q_θ(s, a) − y)
    gap    = mean[logsumexp_a Q_θ(s, a) − Q_θ(s, a_data)]           (≥ 0)
    loss   = L_td + α · gap                                          (α = 0.1 [P])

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
import logging
import multiprocessing
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from crowdlens.config import config_hash, from_dict, to_dict
from crowdlens.data.transitions import TransitionArrays
from crowdlens.models.encoders import GCNEncoder, SARLEncoder
from crowdlens.models.q_network import QNetwork
from crowdlens.provenance import CrowdlensError, build_manifest
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.train.checkpoint import (
    Checkpoint,
    clear_resume_state,
    load_module_tensors,
    load_resume_state,
    module_tensors,
    read_checkpoint,
    run_fingerprint,
    save_checkpoint,
    save_resume_state,
)
from crowdlens.train.config import ENCODER_KINDS, CQLConfig, EncoderKind
from crowdlens.train.features import (
    HUMAN_DIM,
    SELF_DIM,
    TransitionTensors,
    batch_indices,
    episode_ranges,
    in_chunks,
    torch_init_scope,
    transition_tensors,
)
from crowdlens.train.sinks import (
    MetricSink,
    MetricsLog,
    ParquetSink,
    PhaseTimer,
    RerunSink,
    RunningMeans,
    TrainProgress,
    format_status,
    torch_threads,
)

logger = logging.getLogger(__name__)

CHUNK_SIZE = 4096
"""Rows per no-grad forward pass when a whole dataset is evaluated."""


# --------------------------------------------------------------------------- model


def build_q_network(
    encoder: str, cfg: CQLConfig, *, self_dim: int = SELF_DIM, human_dim: int = HUMAN_DIM, n_actions: int = N_ACTIONS
) -> QNetwork:
    """The DQN with the ``encoder`` (``sarl`` or ``gcn``) sized by ``cfg`` (uses torch's global RNG)."""
    if encoder == "sarl":
        enc: SARLEncoder | GCNEncoder = SARLEncoder(
            self_dim=self_dim,
            human_dim=human_dim,
            mlp1_dims=cfg.sarl_mlp1_dims,
            mlp2_dims=cfg.sarl_mlp2_dims,
            attention_dims=cfg.sarl_attention_dims,
        )
    elif encoder == "gcn":
        enc = GCNEncoder(
            self_dim=self_dim,
            human_dim=human_dim,
            embed_dims=cfg.gcn_embed_dims,
            num_layers=cfg.gcn_layers,
            randn_init=cfg.gcn_randn_init,
        )
    else:
        raise CrowdlensError(f"unknown encoder {encoder!r}; choose one of {', '.join(ENCODER_KINDS)}")
    return QNetwork(enc, head_dims=cfg.head_dims, n_actions=n_actions)


def _model_meta(net: QNetwork, encoder: str) -> dict[str, Any]:
    return {
        "encoder": encoder,
        "self_dim": SELF_DIM,
        "human_dim": HUMAN_DIM,
        "n_actions": net.n_actions,
        "latent_dim": net.latent_dim,
    }


# --------------------------------------------------------------------------- functional core


class CQLTerms(NamedTuple):
    """The pieces of the CQL loss of one batch (scalars; ``loss`` carries the gradient)."""

    loss: Tensor
    td_loss: Tensor
    gap: Tensor
    q_data: Tensor
    logsumexp: Tensor


def double_dqn_targets(
    reward: Tensor, discount: Tensor, terminal: Tensor, next_q_online: Tensor, next_q_target: Tensor
) -> Tensor:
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


def dataset_q_values(net: QNetwork, obs: Tensor, mask: Tensor, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """Q(s, ·) (M, A) of a whole dataset's states, in no-grad chunks."""
    index = torch.arange(obs.shape[0])
    return in_chunks(lambda idx: net.q_values(obs[idx], mask[idx]), index, chunk_size)


def dataset_latents(net: QNetwork, obs: Tensor, mask: Tensor, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """h = f_θ(s) (M, latent_dim) of a whole dataset's states, in no-grad chunks."""
    index = torch.arange(obs.shape[0])
    return in_chunks(lambda idx: net.latent(obs[idx], mask[idx]), index, chunk_size)


# --------------------------------------------------------------------------- results and loading


@dataclass(frozen=True, slots=True)
class PolicyTrainResult:
    """What ``train_policy`` produced.

    Attributes:
        checkpoint: the ``policy.safetensors`` file.
        sha256: its sha256.
        encoder: ``sarl`` or ``gcn``.
        seed: training seed.
        steps: gradient steps.
        final_metrics: the last logged row plus ``final/*`` whole-dataset diagnostics
            (``final/agreement``: share of states whose greedy action is the data action;
            ``final/q_data``, ``final/q_max``: mean Q at the data / greedy action).
        wall_time_s: seconds, including dataset evaluation and writing.
        timing_s: seconds per phase (sample, forward, backward, optimizer, target_table, …).
        metrics_path: ``metrics.parquet``.
        recording_path: ``train.rrd``.
    """

    checkpoint: Path
    sha256: str
    encoder: str
    seed: int
    steps: int
    final_metrics: dict[str, float]
    wall_time_s: float
    timing_s: dict[str, float]
    metrics_path: Path
    recording_path: Path

    def summary(self) -> dict[str, Any]:
        """A flat, printable summary."""
        keys = ("train/cql/td_loss", "train/cql/cql_term", "train/cql/q_data", "train/cql/gap", "final/agreement")
        return {
            "kind": "policy",
            "encoder": self.encoder,
            "seed": self.seed,
            "steps": self.steps,
            **{k: self.final_metrics[k] for k in keys if k in self.final_metrics},
            "wall_time_s": round(self.wall_time_s, 1),
            "checkpoint": str(self.checkpoint),
        }


@dataclass(frozen=True, slots=True)
class EnsembleTrainResult:
    """What ``train_ensemble`` produced: the ensemble file and each member's result."""

    checkpoint: Path
    sha256: str
    members: tuple[PolicyTrainResult, ...]
    wall_time_s: float

    def summary(self) -> dict[str, Any]:
        """A flat, printable summary."""
        tds = [m.final_metrics.get("train/cql/td_loss", float("nan")) for m in self.members]
        return {
            "kind": "ensemble",
            "encoder": self.members[0].encoder,
            "members": len(self.members),
            "seeds": [m.seed for m in self.members],
            "td_loss_per_member": [round(v, 5) for v in tds],
            "wall_time_s": round(self.wall_time_s, 1),
            "checkpoint": str(self.checkpoint),
        }


@dataclass(frozen=True, slots=True)
class LoadedPolicy:
    """A policy rebuilt from its checkpoint (in eval mode)."""

    net: QNetwork
    encoder: str
    config: CQLConfig
    checkpoint: Checkpoint


@dataclass(frozen=True, slots=True)
class LoadedEnsemble:
    """An ensemble rebuilt from its checkpoint (members in eval mode, in seed order)."""

    members: tuple[QNetwork, ...]
    seeds: tuple[int, ...]
    encoder: str
    config: CQLConfig
    checkpoint: Checkpoint


def _rebuild(meta: Mapping[str, Any]) -> tuple[CQLConfig, str]:
    try:
        cfg = from_dict(CQLConfig, meta["config"])
        encoder = str(meta["model"]["encoder"])
    except (KeyError, TypeError, ValueError) as error:
        raise CrowdlensError(f"the checkpoint's config cannot be rebuilt: {error}") from error
    return cfg, encoder


def _net_from(ckpt: Checkpoint, cfg: CQLConfig, encoder: str, prefix: str) -> QNetwork:
    model = ckpt.meta["model"]
    dims = {name: int(model[name]) for name in ("self_dim", "human_dim", "n_actions")}
    net = build_q_network(encoder, cfg, **dims)
    load_module_tensors(net, ckpt.tensors, prefix)
    return net.eval()


def policy_from_checkpoint(ckpt: Checkpoint) -> LoadedPolicy:
    """Rebuild the policy of an already read ``policy`` checkpoint."""
    if ckpt.kind != "policy":
        raise CrowdlensError(f"{ckpt.path} is a {ckpt.kind} checkpoint, expected a policy checkpoint")
    cfg, encoder = _rebuild(ckpt.meta)
    return LoadedPolicy(net=_net_from(ckpt, cfg, encoder, "q."), encoder=encoder, config=cfg, checkpoint=ckpt)


def load_policy(path: str | Path) -> LoadedPolicy:
    """Read a ``policy`` checkpoint (file or run directory) and rebuild its network."""
    return policy_from_checkpoint(read_checkpoint(path, kind="policy"))


def load_ensemble(path: str | Path) -> LoadedEnsemble:
    """Read an ``ensemble`` checkpoint (file or run directory) and rebuild its members."""
    ckpt = read_checkpoint(path, kind="ensemble")
    cfg, encoder = _rebuild(ckpt.meta)
    seeds = tuple(int(m["seed"]) for m in ckpt.meta["members"])
    members = tuple(_net_from(ckpt, cfg, encoder, f"member{k}.") for k in range(len(seeds)))
    return LoadedEnsemble(members=members, seeds=seeds, encoder=encoder, config=cfg, checkpoint=ckpt)


# --------------------------------------------------------------------------- training shell


def train_policy(
    transitions: TransitionArrays,
    cfg: CQLConfig,
    *,
    encoder: EncoderKind = "sarl",
    seed: int = 0,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> PolicyTrainResult:
    """Train one DQN with CQL and write ``policy.safetensors``, ``metrics.parquet`` and ``train.rrd``.

    Args:
        transitions: the offline dataset (world frame).
        cfg: hyperparameters.
        encoder: ``sarl`` or ``gcn``.
        seed: root seed (initialisation and batches derive from it).
        out_dir: run directory (created); a ``resume/`` subdirectory holds periodic state.
        dataset_hashes: dataset file name → sha256, recorded in the checkpoint.
        resume: continue from ``out_dir/resume`` if present (same config, seed and data).
        progress: show a progress bar on stderr.
        sinks: extra metric sinks (the parquet and rerun sinks are always attached).
        threads: ``torch.set_num_threads`` for the run (None: leave it).

    Returns:
        The summary (checkpoint path, final metrics, wall time, time per phase).

    Raises:
        CrowdlensError: bad dataset, or a resume state of another run.
    """
    with torch_threads(threads):
        data = transition_tensors(transitions, cfg.gamma)
        return _train_policy_on(
            data, cfg, encoder=encoder, seed=seed, out_dir=Path(out_dir), dataset_hashes=dict(dataset_hashes),
            resume=resume, progress=progress, sinks=sinks,
        )  # fmt: skip


def _train_policy_on(
    data: TransitionTensors,
    cfg: CQLConfig,
    *,
    encoder: str,
    seed: int,
    out_dir: Path,
    dataset_hashes: dict[str, str],
    resume: bool,
    progress: bool,
    sinks: Sequence[MetricSink],
    description: str | None = None,
) -> PolicyTrainResult:
    start_time = time.perf_counter()
    if encoder not in ENCODER_KINDS:
        raise CrowdlensError(f"unknown encoder {encoder!r}; choose one of {', '.join(ENCODER_KINDS)}")
    timer = PhaseTimer()
    cfg_dict = to_dict(cfg)
    fingerprint = run_fingerprint(kind="policy", config=cfg_dict, encoder=encoder, seed=seed, datasets=dataset_hashes)
    resume_dir = out_dir / "resume"
    manifest = build_manifest(
        kind="policy", config=cfg_dict, config_hash=config_hash(cfg), seed=seed, inputs=dataset_hashes,
        extra={"encoder": encoder, "torch": torch.__version__},
    )  # fmt: skip
    log = MetricsLog(
        [
            ParquetSink(out_dir / "metrics.parquet", manifest),
            RerunSink(out_dir / "train.rrd", recording_id=f"policy-{encoder}-{config_hash(cfg)}-s{seed}"),
            *sinks,
        ]
    )

    with torch_init_scope(seed):
        net = build_q_network(encoder, cfg)
    target_net = copy.deepcopy(net)
    for p in target_net.parameters():
        p.requires_grad_(False)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)

    logger.info(
        "CQL %s seed %d: %d steps, batch %d, lr %g, alpha %g, hard target sync every %d steps",
        encoder, seed, cfg.n_steps, cfg.batch_size, cfg.lr, cfg.alpha, cfg.target_update_interval,
    )  # fmt: skip
    start_step = 0
    if not resume:
        clear_resume_state(resume_dir)
    state = load_resume_state(resume_dir, fingerprint=fingerprint) if resume else None
    if state is not None:
        load_module_tensors(net, state.tensors, "online.")
        load_module_tensors(target_net, state.tensors, "target.")
        optimizer.load_state_dict(state.optimizer)
        start_step = state.step
        log.replay(state.rows)
        logger.info("resuming %s policy in %s at step %d", encoder, out_dir, start_step)
    elif resume:
        logger.info("no resume state in %s; starting from step 0", resume_dir)

    n = len(data)
    next_q_table: Tensor | None = None
    means = RunningMeans()
    label = description or f"cql {encoder} s{seed}"
    with TrainProgress(label, cfg.n_steps, enabled=progress, completed=start_step) as bar:
        for step in range(start_step, cfg.n_steps):
            if step % cfg.target_update_interval == 0 or next_q_table is None:
                with timer("target_table"):
                    if step % cfg.target_update_interval == 0:
                        target_net.load_state_dict(net.state_dict())
                    next_q_table = dataset_q_values(target_net, data.next_obs, data.next_mask)
            with timer("sample"):
                idx = batch_indices(seed, step, n, cfg.batch_size)
                batch = data.take(idx)
                next_q_target = next_q_table[idx]
            means.add(cql_update(net, optimizer, batch, next_q_target, cfg, timer).named())
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.n_steps:
                log.write(done, means.pop())
                bar.update(done, format_status(log.last, ("train/cql/td_loss", "train/cql/gap", "train/cql/q_data")))
            if done % cfg.checkpoint_every == 0 and done < cfg.n_steps:
                with timer("checkpoint"):
                    save_resume_state(
                        resume_dir, fingerprint=fingerprint, step=done,
                        tensors={**module_tensors(net, "online."), **module_tensors(target_net, "target.")},
                        optimizer=optimizer.state_dict(), rows=log.rows,
                    )  # fmt: skip

    with timer("final_eval"):
        net.eval()
        q_all = dataset_q_values(net, data.obs, data.mask)
        q_data = q_all.gather(1, data.action.unsqueeze(1)).squeeze(1)
        final = {
            **log.last,
            "final/agreement": float((q_all.argmax(dim=1) == data.action).float().mean()),
            "final/q_data": float(q_data.mean()),
            "final/q_max": float(q_all.max(dim=1).values.mean()),
        }
    with timer("write"):
        checkpoint = out_dir / "policy.safetensors"
        sha = save_checkpoint(
            checkpoint,
            kind="policy",
            tensors=module_tensors(net, "q."),
            meta={
                "config": cfg_dict, "config_hash": config_hash(cfg), "model": _model_meta(net, encoder),
                "datasets": dataset_hashes, "dataset_episode_seeds": episode_ranges(data.episode), "parents": {},
                "seed": seed, "steps": cfg.n_steps, "final_metrics": final, "manifest": manifest,
            },
        )  # fmt: skip
        log.close()
        clear_resume_state(resume_dir)
    wall = time.perf_counter() - start_time
    logger.info("trained %s policy (seed %d) in %.1f s: %s", encoder, seed, wall, checkpoint)
    return PolicyTrainResult(
        checkpoint=checkpoint, sha256=sha, encoder=encoder, seed=seed, steps=cfg.n_steps, final_metrics=final,
        wall_time_s=wall, timing_s=timer.as_dict(), metrics_path=out_dir / "metrics.parquet",
        recording_path=out_dir / "train.rrd",
    )  # fmt: skip


def _member_worker(
    transitions: TransitionArrays,
    cfg: CQLConfig,
    encoder: str,
    seed: int,
    out_dir: Path,
    dataset_hashes: dict[str, str],
    resume: bool,
) -> PolicyTrainResult:
    """One ensemble member in a worker process (one torch thread)."""
    with torch_threads(1):
        data = transition_tensors(transitions, cfg.gamma)
        return _train_policy_on(
            data, cfg, encoder=encoder, seed=seed, out_dir=out_dir, dataset_hashes=dataset_hashes, resume=resume,
            progress=False, sinks=(),
        )  # fmt: skip


def train_ensemble(
    transitions: TransitionArrays,
    cfg: CQLConfig,
    *,
    encoder: EncoderKind = "sarl",
    seed: int = 0,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    members: int = 4,
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
    workers: int = 1,
) -> EnsembleTrainResult:
    """Train ``members`` policies with seeds seed + 0 … seed + members − 1 into ``ensemble.safetensors``.

    Each member is a full ``train_policy`` run in ``out_dir/member<k>/`` (own metrics and resume
    state); the ensemble file holds their weights under the prefixes ``member<k>.``. With
    ``resume=True`` a member whose checkpoint already exists is reused, not retrained.

    Args:
        transitions, cfg, encoder, seed, out_dir, dataset_hashes, resume, progress, threads:
            as in ``train_policy``.
        members: ensemble size (the paper: 4).
        sinks: extra sinks for every member (serial mode only).
        workers: members trained concurrently in worker processes with one torch thread each
            (2 uses both cores of a 2-core machine better than 2 threads for one member). A
            member's result depends on the thread count, so change ``workers`` only together with
            the expectation of bitwise-identical weights.

    Raises:
        CrowdlensError: bad dataset or resume state.
        ValueError: ``members`` < 1, or ``sinks`` with ``workers`` > 1.
    """
    if members < 1:
        raise ValueError("an ensemble needs at least one member")
    if workers > 1 and sinks:
        raise ValueError("extra sinks cannot be sent to worker processes; use workers=1")
    start_time = time.perf_counter()
    out = Path(out_dir)
    hashes = dict(dataset_hashes)
    seeds = [seed + k for k in range(members)]
    results: dict[int, PolicyTrainResult] = {}

    def reuse(k: int) -> PolicyTrainResult | None:
        existing = out / f"member{k}" / "policy.safetensors"
        if not (resume and existing.is_file()):
            return None
        loaded = load_policy(existing)
        meta = loaded.checkpoint.meta
        if loaded.config != cfg or meta["seed"] != seeds[k] or meta["datasets"] != hashes or loaded.encoder != encoder:
            return None
        logger.info("reusing ensemble member %d from %s", k, existing)
        return PolicyTrainResult(
            checkpoint=existing, sha256=loaded.checkpoint.sha256, encoder=encoder, seed=seeds[k],
            steps=int(meta["steps"]), final_metrics=dict(meta["final_metrics"]), wall_time_s=0.0, timing_s={},
            metrics_path=existing.parent / "metrics.parquet", recording_path=existing.parent / "train.rrd",
        )  # fmt: skip

    todo = []
    for k in range(members):
        reused = reuse(k)
        if reused is None:
            todo.append(k)
        else:
            results[k] = reused

    with torch_threads(threads):
        if workers <= 1:
            data = transition_tensors(transitions, cfg.gamma)
            for k in todo:
                results[k] = _train_policy_on(
                    data, cfg, encoder=encoder, seed=seeds[k], out_dir=out / f"member{k}", dataset_hashes=hashes,
                    resume=resume, progress=progress, sinks=sinks,
                    description=f"cql {encoder} member {k + 1}/{members}",
                )  # fmt: skip
        else:
            context = multiprocessing.get_context("spawn")
            with (
                concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool,
                TrainProgress(f"cql {encoder} ensemble", members, enabled=progress, completed=len(results)) as bar,
            ):
                futures = {
                    pool.submit(
                        _member_worker, transitions, cfg, encoder, seeds[k], out / f"member{k}", hashes, resume
                    ): k
                    for k in todo
                }
                for future in concurrent.futures.as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.update(len(results), f"member {futures[future]} done")

    ordered = tuple(results[k] for k in range(members))
    tensors: dict[str, Tensor] = {}
    for k, result in enumerate(ordered):
        ckpt = read_checkpoint(result.checkpoint, kind="policy")
        tensors.update({f"member{k}.{name[len('q.') :]}": t for name, t in ckpt.tensors.items()})
        model = ckpt.meta["model"]
    checkpoint = out / "ensemble.safetensors"
    manifest = build_manifest(
        kind="ensemble", config=to_dict(cfg), config_hash=config_hash(cfg), seed=seed, inputs=hashes,
        extra={"encoder": encoder, "torch": torch.__version__, "members": members},
    )  # fmt: skip
    sha = save_checkpoint(
        checkpoint,
        kind="ensemble",
        tensors=tensors,
        meta={
            "config": to_dict(cfg), "config_hash": config_hash(cfg), "model": model, "datasets": hashes, "parents": {},
            "dataset_episode_seeds": episode_ranges(transitions.episode), "seed": seed, "steps": cfg.n_steps,
            "manifest": manifest,
            "members": [
                {"seed": r.seed, "sha256": r.sha256, "file": f"member{k}/policy.safetensors",
                 "final_metrics": r.final_metrics}
                for k, r in enumerate(ordered)
            ],
        },
    )  # fmt: skip
    return EnsembleTrainResult(
        checkpoint=checkpoint, sha256=sha, members=ordered, wall_time_s=time.perf_counter() - start_time
    )
