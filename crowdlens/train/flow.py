"""Fitting the density p(h, a) = p(h | a) · p̂(a) of the frozen policy's latent (paper §IV.D).

Reference: C. Durkan, A. Bekasov, I. Murray, G. Papamakarios, "Neural spline flows",
NeurIPS 2019 (ref. [23] of the paper), through nflows.

    h = f_θ(s)                          frozen encoder of the trained DQN
    z = (h − μ)/s                       μ, s: training-split mean and (floored) std
    L = −mean log p(z + ε | a)           ε ~ N(0, jitter²), a minibatch of training pairs
    p̂(a) = (count(a) + 1)/(M + 81)      add-one-smoothed action frequency of the training split
    E(s, a) = −log p(h | a) − log p̂(a)  the LDM's label, nats

The split is by episode (``heldout_fraction`` of the episodes). Training stops early when the
held-out NLL −mean log p(h | a) has not improved for ``patience`` evaluations, and the best
evaluated state is kept. m and σ, the mean and std of E over the training split's pairs, set the
detector threshold δ = m + kσ (paper §V.B).

Metrics (one row per evaluation, all NLLs in nats of h, i.e. −log p(h | a)):
``train/flow/nll_batch`` (mean training-batch NLL since the last row, jittered inputs),
``train/flow/heldout_nll``, ``train/flow/best_heldout_nll``, ``train/flow/lr``,
``train/flow/grad_norm``; at the end ``final/flow/{train_nll, heldout_nll, m, sigma,
heldout_mean_energy}`` of the kept state.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from crowdlens.config import config_hash, from_dict, to_dict
from crowdlens.data.transitions import TransitionArrays
from crowdlens.models.flow import LatentFlow
from crowdlens.provenance import CrowdlensError, build_manifest
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.train.checkpoint import (
    Checkpoint,
    clear_resume_state,
    load_module_tensors,
    load_resume_state,
    module_tensors,
    read_checkpoint,
    require_parent,
    run_fingerprint,
    save_checkpoint,
    save_resume_state,
)
from crowdlens.train.config import FlowConfig
from crowdlens.train.cql import CHUNK_SIZE, LoadedPolicy, dataset_latents, policy_from_checkpoint
from crowdlens.train.features import (
    batch_indices,
    episode_ranges,
    episode_split,
    in_chunks,
    stream_seed,
    torch_init_scope,
    transition_tensors,
)
from crowdlens.train.sinks import (
    MetricSink,
    MetricsLog,
    ParquetSink,
    PhaseTimer,
    RerunSink,
    TrainProgress,
    format_status,
    torch_threads,
)

logger = logging.getLogger(__name__)

STREAM_JITTER = "flow_jitter"


# --------------------------------------------------------------------------- functional core


def build_flow(latent_dim: int, cfg: FlowConfig, n_actions: int = N_ACTIONS) -> LatentFlow:
    """The conditional spline flow sized by ``cfg`` (uses torch's global RNG)."""
    return LatentFlow(
        latent_dim=latent_dim,
        n_actions=n_actions,
        num_layers=cfg.num_layers,
        hidden_features=cfg.hidden_features,
        num_blocks=cfg.num_blocks,
        num_bins=cfg.num_bins,
        tail_bound=cfg.tail_bound,
        context_dim=cfg.context_dim,
    )


def latent_standardization(latents: Tensor, min_std: float) -> tuple[Tensor, Tensor]:
    """Mean (D,) and std (D,) of latents (M, D), the std floored at ``min_std``."""
    mean = latents.mean(dim=0)
    std = latents.std(dim=0, correction=0).clamp(min=min_std)
    return mean, std


def action_log_prior(actions: Tensor, n_actions: int) -> Tensor:
    """log p̂(a) (n_actions,) with add-one smoothing: log((count(a) + 1)/(M + n_actions))."""
    counts = torch.bincount(actions, minlength=n_actions).to(torch.float64)
    return torch.log((counts + 1.0) / (counts.sum() + n_actions)).to(torch.float32)


def flow_nll(flow: LatentFlow, z: Tensor, action: Tensor) -> Tensor:
    """The training loss −mean log p(z | a) over standardized latents z (B, D) (nats)."""
    return -flow.log_prob_standardized(z, action).mean()


def cosine_lr(step: int, total: int, lr: float, lr_final: float) -> float:
    """Cosine decay from ``lr`` at step 0 to ``lr_final`` at ``total``."""
    progress = min(step / max(total, 1), 1.0)
    return lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * progress))


def dataset_energies(flow: LatentFlow, latents: Tensor, actions: Tensor, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """E(h, a) (M,) of every pair, in no-grad chunks."""
    index = torch.arange(latents.shape[0])
    return in_chunks(lambda idx: flow.energy(latents[idx], actions[idx]), index, chunk_size)


@dataclass(frozen=True, slots=True)
class EnergyStats:
    """Statistics of E = −log p(h, a) over the flow's training pairs (nats).

    Attributes:
        m: mean of E (the paper's m).
        sigma: std of E (the paper's σ).
        e_min: smallest E.
        e_max: largest E.
    """

    m: float
    sigma: float
    e_min: float
    e_max: float

    def threshold(self, k: float) -> float:
        """δ = m + kσ (nats)."""
        return self.m + k * self.sigma

    @property
    def mean(self) -> float:
        """Alias of ``m``."""
        return self.m

    @property
    def std(self) -> float:
        """Alias of ``sigma``."""
        return self.sigma

    @staticmethod
    def of(energies: Tensor) -> EnergyStats:
        """The statistics of a (M,) tensor of energies."""
        values = energies.to(torch.float64)
        return EnergyStats(
            m=float(values.mean()),
            sigma=float(values.std(correction=0)),
            e_min=float(values.min()),
            e_max=float(values.max()),
        )


# --------------------------------------------------------------------------- results and loading


@dataclass(frozen=True, slots=True)
class FlowTrainResult:
    """What ``train_flow`` produced.

    Attributes:
        checkpoint: the ``flow.safetensors`` file.
        sha256: its sha256.
        steps: steps run (≤ max_steps; early stopping), best_step: the kept state's step.
        train_nll, heldout_nll: −mean log p(h | a) of the kept state (nats).
        stats: E statistics over the training pairs (m, σ …).
        heldout_mean_energy: mean E over the held-out pairs.
        wall_time_s, timing_s: seconds in total and per phase.
    """

    checkpoint: Path
    sha256: str
    steps: int
    best_step: int
    train_nll: float
    heldout_nll: float
    stats: EnergyStats
    heldout_mean_energy: float
    wall_time_s: float
    timing_s: dict[str, float]
    metrics_path: Path
    recording_path: Path

    def summary(self) -> dict[str, Any]:
        """A flat, printable summary."""
        return {
            "kind": "flow",
            "steps": self.steps,
            "best_step": self.best_step,
            "train_nll": round(self.train_nll, 3),
            "heldout_nll": round(self.heldout_nll, 3),
            "m": round(self.stats.m, 3),
            "sigma": round(self.stats.sigma, 3),
            "wall_time_s": round(self.wall_time_s, 1),
            "checkpoint": str(self.checkpoint),
        }


@dataclass(frozen=True, slots=True)
class LoadedFlow:
    """A flow rebuilt from its checkpoint (eval mode), with its energy statistics."""

    flow: LatentFlow
    config: FlowConfig
    stats: EnergyStats
    checkpoint: Checkpoint


def _as_checkpoint(policy: str | Path | Checkpoint, kind: str) -> Checkpoint:
    return policy if isinstance(policy, Checkpoint) else read_checkpoint(policy, kind=kind)


def load_flow(path: str | Path, *, policy: str | Path | Checkpoint) -> LoadedFlow:
    """Read a ``flow`` checkpoint and rebuild it; refuse it unless built on ``policy``.

    Raises:
        CrowdlensError: not a flow checkpoint, or another policy was its parent.
    """
    ckpt = read_checkpoint(path, kind="flow")
    require_parent(ckpt, "policy", _as_checkpoint(policy, "policy"))
    try:
        cfg = from_dict(FlowConfig, ckpt.meta["config"])
        model = ckpt.meta["model"]
        stats = EnergyStats(**ckpt.meta["energy_stats"])
    except (KeyError, TypeError, ValueError) as error:
        raise CrowdlensError(f"the flow checkpoint's config cannot be rebuilt: {error}") from error
    flow = build_flow(int(model["latent_dim"]), cfg, int(model["n_actions"]))
    load_module_tensors(flow, ckpt.tensors, "flow.")
    return LoadedFlow(flow=flow.eval(), config=cfg, stats=stats, checkpoint=ckpt)


# --------------------------------------------------------------------------- training shell


def train_flow(
    policy_checkpoint: str | Path,
    transitions: TransitionArrays,
    cfg: FlowConfig,
    *,
    seed: int = 0,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> FlowTrainResult:
    """Fit the flow on the frozen policy's latents; write ``flow.safetensors`` and the metrics.

    Args:
        policy_checkpoint: the ``policy`` checkpoint whose encoder defines h.
        transitions: the offline dataset (the policy's training set).
        cfg: hyperparameters.
        seed: root seed (split, initialisation, batches, jitter).
        out_dir: run directory.
        dataset_hashes: dataset file name → sha256.
        resume: continue from ``out_dir/resume`` if present.
        progress: progress bar on stderr.
        sinks: extra metric sinks.
        threads: ``torch.set_num_threads`` for the run.

    Raises:
        CrowdlensError: bad checkpoint, dataset or resume state.
    """
    with torch_threads(threads):
        policy = policy_from_checkpoint(read_checkpoint(policy_checkpoint, kind="policy"))
        return _train_flow(
            policy, transitions, cfg, seed=seed, out_dir=Path(out_dir), dataset_hashes=dict(dataset_hashes),
            resume=resume, progress=progress, sinks=sinks,
        )  # fmt: skip


def _train_flow(
    policy: LoadedPolicy,
    transitions: TransitionArrays,
    cfg: FlowConfig,
    *,
    seed: int,
    out_dir: Path,
    dataset_hashes: dict[str, str],
    resume: bool,
    progress: bool,
    sinks: Sequence[MetricSink],
) -> FlowTrainResult:
    start_time = time.perf_counter()
    timer = PhaseTimer()
    with timer("latents"):
        data = transition_tensors(transitions, policy.config.gamma)
        latents = dataset_latents(policy.net, data.obs, data.mask)  # (M, D)
    train_mask, held_mask = episode_split(data.episode, cfg.heldout_fraction, seed)
    mean, std = latent_standardization(latents[train_mask], cfg.min_std)
    log_prior = action_log_prior(data.action[train_mask], N_ACTIONS)

    cfg_dict = to_dict(cfg)
    parent = policy.checkpoint.parent_record()
    fingerprint = run_fingerprint(kind="flow", config=cfg_dict, seed=seed, datasets=dataset_hashes, parent=parent)
    manifest = build_manifest(
        kind="flow", config=cfg_dict, config_hash=config_hash(cfg), seed=seed,
        inputs={**dataset_hashes, "policy": policy.checkpoint.sha256}, extra={"torch": torch.__version__},
    )  # fmt: skip
    log = MetricsLog(
        [
            ParquetSink(out_dir / "metrics.parquet", manifest),
            RerunSink(
                out_dir / "train.rrd", recording_id=f"flow-{config_hash(cfg)}-s{seed}-{policy.checkpoint.sha256[:8]}"
            ),
            *sinks,
        ]
    )
    with torch_init_scope(seed):
        flow = build_flow(latents.shape[1], cfg)
    flow.set_statistics(mean, std, log_prior)
    optimizer = torch.optim.Adam(flow.parameters(), lr=cfg.lr, fused=True)

    z_train = flow.standardize(latents[train_mask])
    a_train = data.action[train_mask]
    h_held, a_held = latents[held_mask], data.action[held_mask]
    h_train_eval, a_train_eval = latents[train_mask], a_train

    def nll(h: Tensor, a: Tensor) -> float:
        index = torch.arange(h.shape[0])
        return float(in_chunks(lambda idx: -flow.log_prob(h[idx], a[idx]), index, CHUNK_SIZE).mean())

    resume_dir = out_dir / "resume"
    start_step, best_nll, best_step, bad_evals = 0, math.inf, 0, 0
    best_state = copy.deepcopy(flow.state_dict())
    if not resume:
        clear_resume_state(resume_dir)
    state = load_resume_state(resume_dir, fingerprint=fingerprint) if resume else None
    if state is not None:
        load_module_tensors(flow, state.tensors, "flow.")
        best_state = {k[len("best.") :]: v for k, v in state.tensors.items() if k.startswith("best.")}
        optimizer.load_state_dict(state.optimizer)
        start_step = state.step
        best_nll = float(state.extra["best_nll"])
        best_step, bad_evals = int(state.extra["best_step"]), int(state.extra["bad_evals"])
        log.replay(state.rows)
        logger.info("resuming flow in %s at step %d", out_dir, start_step)

    n_train = int(z_train.shape[0])
    log_det_std = float(torch.log(std).sum())
    step = start_step
    loss_sum = torch.zeros(())
    loss_count = 0
    stopped = bad_evals >= cfg.patience
    with TrainProgress("flow", cfg.max_steps, enabled=progress, completed=start_step) as bar:
        while step < cfg.max_steps and not stopped:
            with timer("sample"):
                idx = batch_indices(seed, step, n_train, cfg.batch_size)
                z = z_train[idx]
                if cfg.jitter > 0:
                    noise_gen = torch.Generator().manual_seed(stream_seed(seed, STREAM_JITTER, step))
                    z = z + cfg.jitter * torch.randn(z.shape, generator=noise_gen)
                for group in optimizer.param_groups:
                    group["lr"] = cosine_lr(step, cfg.max_steps, cfg.lr, cfg.lr_final)
            with timer("forward"):
                loss = flow_nll(flow, z, a_train[idx])
            with timer("backward"):
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
            with timer("optimizer"):
                grad_norm = torch.nn.utils.clip_grad_norm_(flow.parameters(), cfg.grad_clip_norm)
                optimizer.step()
            loss_sum = loss_sum + loss.detach()
            loss_count += 1
            step += 1
            if step % cfg.eval_every == 0 or step == cfg.max_steps:
                with timer("eval"):
                    flow.eval()
                    held = nll(h_held, a_held)
                    flow.train()
                if held < best_nll:
                    best_nll, best_step, bad_evals = held, step, 0
                    best_state = copy.deepcopy(flow.state_dict())
                else:
                    bad_evals += 1
                stopped = bad_evals >= cfg.patience
                log.write(step, {
                    # the batch loss is in z units; adding Σ log s puts it in h units like the held-out NLL
                    "train/flow/nll_batch": float(loss_sum) / max(loss_count, 1) + log_det_std,
                    "train/flow/heldout_nll": held,
                    "train/flow/best_heldout_nll": best_nll,
                    "train/flow/lr": optimizer.param_groups[0]["lr"],
                    "train/flow/grad_norm": float(grad_norm),
                })  # fmt: skip
                loss_sum, loss_count = torch.zeros(()), 0
                bar.update(step, format_status(log.last, ("train/flow/nll_batch", "train/flow/heldout_nll")))
                if step < cfg.max_steps and not stopped:
                    with timer("checkpoint"):
                        save_resume_state(
                            resume_dir, fingerprint=fingerprint, step=step,
                            tensors={**module_tensors(flow, "flow."),
                                     **{f"best.{k}": v.detach().clone().contiguous() for k, v in best_state.items()}},
                            optimizer=optimizer.state_dict(), rows=log.rows,
                            extra={"best_nll": best_nll, "best_step": best_step, "bad_evals": bad_evals},
                        )  # fmt: skip
    if stopped:
        logger.info("flow: held-out NLL did not improve for %d evaluations; stopped at step %d", cfg.patience, step)

    flow.load_state_dict(best_state)
    flow.eval()
    with timer("labels"):
        energies = dataset_energies(flow, latents, data.action)
        stats = EnergyStats.of(energies[train_mask])
        train_nll = nll(h_train_eval, a_train_eval)
        held_nll = nll(h_held, a_held)
    final = {
        "final/flow/train_nll": train_nll,
        "final/flow/heldout_nll": held_nll,
        "final/flow/m": stats.m,
        "final/flow/sigma": stats.sigma,
        "final/flow/heldout_mean_energy": float(energies[held_mask].mean()),
    }
    log.write(step, final)
    with timer("write"):
        checkpoint = out_dir / "flow.safetensors"
        sha = save_checkpoint(
            checkpoint,
            kind="flow",
            tensors=module_tensors(flow, "flow."),
            meta={
                "config": cfg_dict, "config_hash": config_hash(cfg),
                "model": {"latent_dim": int(latents.shape[1]), "n_actions": N_ACTIONS,
                          "encoder": policy.encoder},
                "datasets": dataset_hashes, "dataset_episode_seeds": episode_ranges(data.episode),
                "parents": {"policy": parent}, "seed": seed, "steps": step,
                "best_step": best_step, "energy_stats": _stats_dict(stats),
                "standardization": {"mean": mean.tolist(), "std": std.tolist()},
                "log_prior": log_prior.tolist(),
                "heldout_episodes": sorted(int(e) for e in torch.unique(data.episode[held_mask]).tolist()),
                "final_metrics": final, "manifest": manifest,
            },
        )  # fmt: skip
        log.close()
        clear_resume_state(resume_dir)
    wall = time.perf_counter() - start_time
    logger.info("trained flow in %.1f s (held-out NLL %.3f): %s", wall, held_nll, checkpoint)
    return FlowTrainResult(
        checkpoint=checkpoint, sha256=sha, steps=step, best_step=best_step, train_nll=train_nll,
        heldout_nll=held_nll, stats=stats, heldout_mean_energy=final["final/flow/heldout_mean_energy"],
        wall_time_s=wall, timing_s=timer.as_dict(), metrics_path=out_dir / "metrics.parquet",
        recording_path=out_dir / "train.rrd",
    )  # fmt: skip


def _stats_dict(stats: EnergyStats) -> dict[str, float]:
    return {"m": stats.m, "sigma": stats.sigma, "e_min": stats.e_min, "e_max": stats.e_max}
