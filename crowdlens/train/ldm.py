"""Training the Lyapunov density model G(h, a) on the frozen latent (paper §IV.D, eqs. 10–11).

Reference: K. Kang, P. Gradu, J. J. Choi, M. Janner, C. Tomlin, S. Levine, "Lyapunov density
models: constraining distribution shift in learning-based control", ICML 2022 (ref. [9]).

Labels E = clip(−log p(h, a), E_lo, E_hi) come from the flow once, for every dataset pair
(E_lo/E_hi = min/max of E over the flow's training pairs ∓ ``label_clip_sigmas``·σ). With the
online net G, the Polyak-averaged target net Ḡ and a transition (h, a, h', terminal):

    a*   = argmin_a' G(h', a')                                       (double-Q style)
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
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from crowdlens.config import config_hash, from_dict, to_dict
from crowdlens.data.transitions import TransitionArrays
from crowdlens.models.ldm import LDMNetwork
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
from crowdlens.train.config import LDMConfig
from crowdlens.train.cql import CHUNK_SIZE, dataset_latents, policy_from_checkpoint
from crowdlens.train.features import batch_indices, episode_ranges, in_chunks, torch_init_scope, transition_tensors
from crowdlens.train.flow import EnergyStats, dataset_energies, load_flow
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


# --------------------------------------------------------------------------- functional core


def build_ldm(latent_dim: int, cfg: LDMConfig, n_actions: int = N_ACTIONS) -> LDMNetwork:
    """The G network sized by ``cfg`` (uses torch's global RNG)."""
    return LDMNetwork(latent_dim=latent_dim, n_actions=n_actions, hidden_dims=cfg.hidden_dims)


def ldm_targets(energy: Tensor, terminal: Tensor, next_g_online: Tensor, next_g_target: Tensor, gamma: float) -> Tensor:
    """Backup targets B (B,) of the LDM.

    Args:
        energy: (B,) labels E(h, a), nats.
        terminal: (B,) bool; terminal rows back up E alone.
        next_g_online: (B, A) online G at h' (selects a* = argmin).
        next_g_target: (B, A) target G at h' (evaluates a*).
        gamma: 1 for the paper's undiscounted backup; < 1 for Fisac's discounted form.
    """
    best = next_g_online.argmin(dim=1, keepdim=True)  # (B, 1)
    backup = torch.maximum(energy, next_g_target.gather(1, best).squeeze(1))  # (B,)
    if gamma < 1.0:
        backup = (1.0 - gamma) * energy + gamma * backup
    return torch.where(terminal, energy, backup)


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
            "train/ldm/loss": self.loss, "train/ldm/td_loss": self.td_loss, "train/ldm/td_error": self.td_error,
            "train/ldm/cql_term": self.cql_term, "train/ldm/g_data": self.g_data, "train/ldm/raised": self.raised,
            "train/ldm/grad_norm": self.grad_norm,
        }  # fmt: skip


class LDMBatch(NamedTuple):
    """B transitions in latent space: h (B, D), a (B,), E (B,), h' (B, D), terminal (B,)."""

    latent: Tensor
    action: Tensor
    energy: Tensor
    next_latent: Tensor
    terminal: Tensor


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
            with torch.no_grad():
                target = ldm_targets(
                    batch.energy, batch.terminal, net(batch.next_latent), target_net(batch.next_latent), cfg.gamma
                )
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


def fit_ldm(
    data: LDMBatch,
    cfg: LDMConfig,
    *,
    n_actions: int,
    seed: int,
    log: MetricsLog | None = None,
    progress: bool = False,
    resume_dir: Path | None = None,
    fingerprint: str = "",
    timer: PhaseTimer | None = None,
) -> LDMNetwork:
    """Train G on latent transitions (the LDM's core, independent of policy and flow).

    Args:
        data: all M transitions in latent space, labels already clipped.
        cfg: hyperparameters.
        n_actions: number of discrete actions.
        seed: initialisation and batches derive from it.
        log: where metrics go (None: discarded).
        progress: progress bar on stderr.
        resume_dir: where periodic state is written and, if it exists, resumed from (None: no
            resumable state).
        fingerprint: identifies the run in the resume state.
        timer: phase timer.

    Returns:
        The trained online network (eval mode).
    """
    timer = timer or PhaseTimer()
    log = log or MetricsLog([])
    with torch_init_scope(seed):
        net = build_ldm(int(data.latent.shape[1]), cfg, n_actions)
    with torch.no_grad():
        net.output_layer.bias.fill_(float(data.energy.mean()))
    target_net = copy.deepcopy(net)
    for p in target_net.parameters():
        p.requires_grad_(False)
    optimizer = torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)
    logger.info(
        "LDM: %d warm-start + %d backup steps, batch %d, lr %g, beta %g, Polyak tau %g, gamma %g",
        cfg.warm_start_steps, cfg.n_steps, cfg.batch_size, cfg.lr, cfg.beta, cfg.tau, cfg.gamma,
    )  # fmt: skip
    start_step = 0
    state = load_resume_state(resume_dir, fingerprint=fingerprint) if resume_dir is not None else None
    if state is not None:
        load_module_tensors(net, state.tensors, "online.")
        load_module_tensors(target_net, state.tensors, "target.")
        optimizer.load_state_dict(state.optimizer)
        start_step = state.step
        log.replay(state.rows)
        logger.info("resuming LDM at step %d", start_step)

    n = int(data.action.shape[0])
    means = RunningMeans()
    total = cfg.total_steps
    with TrainProgress("ldm", total, enabled=progress, completed=start_step) as bar:
        for step in range(start_step, total):
            warm = step < cfg.warm_start_steps
            if step == cfg.warm_start_steps:
                target_net.load_state_dict(net.state_dict())
            with timer("sample"):
                idx = batch_indices(seed, step, n, cfg.batch_size)
                batch = LDMBatch(*(t[idx] for t in data))
            means.add(ldm_update(net, target_net, optimizer, batch, cfg, warm_start=warm, timer=timer).named())
            done = step + 1
            if done % cfg.log_every == 0 or done == total:
                log.write(done, means.pop())
                bar.update(done, format_status(log.last, ("train/ldm/td_error", "train/ldm/g_data")))
            if resume_dir is not None and done % cfg.checkpoint_every == 0 and done < total:
                with timer("checkpoint"):
                    save_resume_state(
                        resume_dir, fingerprint=fingerprint, step=done,
                        tensors={**module_tensors(net, "online."), **module_tensors(target_net, "target.")},
                        optimizer=optimizer.state_dict(), rows=log.rows,
                    )  # fmt: skip
    return net.eval()


def fallback_shares(g_data: Tensor, stats: EnergyStats, ks: Sequence[float]) -> dict[float, float]:
    """Share of pairs with G(h, a_data) ≥ δ = m + kσ, for each k."""
    return {float(k): float((g_data >= stats.threshold(k)).float().mean()) for k in ks}


# --------------------------------------------------------------------------- results and loading


@dataclass(frozen=True, slots=True)
class LDMTrainResult:
    """What ``train_ldm`` produced.

    Attributes:
        checkpoint: the ``ldm.safetensors`` file; sha256 its hash.
        stats: m, σ (and range) of E over the flow's training pairs; δ = m + kσ.
        label_clip: (E_lo, E_hi) applied to the labels.
        td_error: final mean |G(h, a_data) − B| over the dataset (nats).
        fallback_shares: k → share of dataset pairs with G(h, a_data) ≥ m + kσ.
        energy_shares: k → share with E ≥ m + kσ (what the label alone would flag).
        wall_time_s, timing_s: seconds in total and per phase (``labels`` is the flow's share).

    The metrics table also holds, at the last step: ``final/ldm/td_error``,
    ``final/ldm/g_minus_e`` (mean G(h, a_data) − E), ``final/ldm/clipped_label_share``,
    ``final/ldm/fallback_share_k<k>`` and ``final/ldm/energy_share_k<k>`` (k formatted ``+0.5``).
    """

    checkpoint: Path
    sha256: str
    steps: int
    stats: EnergyStats
    label_clip: tuple[float, float]
    td_error: float
    fallback_shares: dict[float, float]
    energy_shares: dict[float, float]
    wall_time_s: float
    timing_s: dict[str, float]
    metrics_path: Path
    recording_path: Path

    def summary(self) -> dict[str, Any]:
        """A flat, printable summary."""
        return {
            "kind": "ldm",
            "steps": self.steps,
            "m": round(self.stats.m, 3),
            "sigma": round(self.stats.sigma, 3),
            "td_error": round(self.td_error, 4),
            "fallback_share": {f"{k:+g}": round(v, 3) for k, v in self.fallback_shares.items()},
            "energy_share": {f"{k:+g}": round(v, 3) for k, v in self.energy_shares.items()},
            "wall_time_s": round(self.wall_time_s, 1),
            "checkpoint": str(self.checkpoint),
        }


@dataclass(frozen=True, slots=True)
class LoadedLDM:
    """An LDM rebuilt from its checkpoint (eval mode), with the threshold statistics."""

    net: LDMNetwork
    config: LDMConfig
    stats: EnergyStats
    label_clip: tuple[float, float]
    checkpoint: Checkpoint

    def threshold(self, k: float) -> float:
        """δ = m + kσ (nats)."""
        return self.stats.threshold(k)


def load_ldm(
    path: str | Path, *, policy: str | Path | Checkpoint, flow: str | Path | Checkpoint | None = None
) -> LoadedLDM:
    """Read an ``ldm`` checkpoint and rebuild it; refuse it unless built on ``policy`` (and ``flow``).

    Raises:
        CrowdlensError: not an LDM checkpoint, or built on another policy or flow.
    """
    ckpt = read_checkpoint(path, kind="ldm")
    require_parent(ckpt, "policy", policy if isinstance(policy, Checkpoint) else read_checkpoint(policy, kind="policy"))
    if flow is not None:
        require_parent(ckpt, "flow", flow if isinstance(flow, Checkpoint) else read_checkpoint(flow, kind="flow"))
    try:
        cfg = from_dict(LDMConfig, ckpt.meta["config"])
        model = ckpt.meta["model"]
        stats = EnergyStats(**ckpt.meta["energy_stats"])
        lo, hi = ckpt.meta["label_clip"]
    except (KeyError, TypeError, ValueError) as error:
        raise CrowdlensError(f"the LDM checkpoint's config cannot be rebuilt: {error}") from error
    net = build_ldm(int(model["latent_dim"]), cfg, int(model["n_actions"]))
    load_module_tensors(net, ckpt.tensors, "ldm.")
    return LoadedLDM(net=net.eval(), config=cfg, stats=stats, label_clip=(float(lo), float(hi)), checkpoint=ckpt)


# --------------------------------------------------------------------------- training shell


def train_ldm(
    policy_checkpoint: str | Path,
    flow_checkpoint: str | Path,
    transitions: TransitionArrays,
    cfg: LDMConfig,
    *,
    seed: int = 0,
    out_dir: str | Path,
    dataset_hashes: Mapping[str, str],
    resume: bool = False,
    progress: bool = True,
    sinks: Sequence[MetricSink] = (),
    threads: int | None = None,
) -> LDMTrainResult:
    """Label every dataset pair with the flow, fit G, write ``ldm.safetensors`` and the metrics.

    Args:
        policy_checkpoint: the policy whose frozen encoder defines h.
        flow_checkpoint: the flow fitted on that policy's latents (refused otherwise).
        transitions: the offline dataset.
        cfg: hyperparameters.
        seed: root seed.
        out_dir: run directory.
        dataset_hashes: dataset file name → sha256.
        resume: continue from ``out_dir/resume`` if present.
        progress: progress bar on stderr.
        sinks: extra metric sinks.
        threads: ``torch.set_num_threads`` for the run.

    Raises:
        CrowdlensError: bad checkpoints (e.g. a flow of another policy), dataset or resume state.
    """
    start_time = time.perf_counter()
    out = Path(out_dir)
    hashes = dict(dataset_hashes)
    timer = PhaseTimer()
    with torch_threads(threads):
        policy_ckpt = read_checkpoint(policy_checkpoint, kind="policy")
        policy = policy_from_checkpoint(policy_ckpt)
        flow = load_flow(flow_checkpoint, policy=policy_ckpt)
        stats = flow.stats
        with timer("latents"):
            data = transition_tensors(transitions, policy.config.gamma)
            latents = dataset_latents(policy.net, data.obs, data.mask)
            next_latents = dataset_latents(policy.net, data.next_obs, data.next_mask)
        with timer("labels"):
            raw = dataset_energies(flow.flow, latents, data.action)
        lo = stats.e_min - cfg.label_clip_sigmas * stats.sigma
        hi = stats.e_max + cfg.label_clip_sigmas * stats.sigma
        energy = raw.clamp(lo, hi)
        clipped_share = float(((raw < lo) | (raw > hi)).float().mean())
        batch = LDMBatch(latents, data.action, energy, next_latents, data.terminal)

        cfg_dict = to_dict(cfg)
        parents = {"policy": policy_ckpt.parent_record(), "flow": flow.checkpoint.parent_record()}
        fingerprint = run_fingerprint(kind="ldm", config=cfg_dict, seed=seed, datasets=hashes, parents=parents)
        manifest = build_manifest(
            kind="ldm", config=cfg_dict, config_hash=config_hash(cfg), seed=seed,
            inputs={**hashes, "policy": policy_ckpt.sha256, "flow": flow.checkpoint.sha256},
            extra={"torch": torch.__version__},
        )  # fmt: skip
        log = MetricsLog(
            [
                ParquetSink(out / "metrics.parquet", manifest),
                RerunSink(
                    out / "train.rrd", recording_id=f"ldm-{config_hash(cfg)}-s{seed}-{flow.checkpoint.sha256[:8]}"
                ),
                *sinks,
            ]
        )
        resume_dir = out / "resume"
        if not resume:
            clear_resume_state(resume_dir)
        net = fit_ldm(
            batch, cfg, n_actions=N_ACTIONS, seed=seed, log=log, progress=progress, resume_dir=resume_dir,
            fingerprint=fingerprint, timer=timer,
        )  # fmt: skip

        with timer("final_eval"):
            index = torch.arange(len(data))
            g_all = in_chunks(lambda idx: net(latents[idx]), index, CHUNK_SIZE)
            g_next = in_chunks(lambda idx: net(next_latents[idx]), index, CHUNK_SIZE)
            g_data = g_all.gather(1, data.action.unsqueeze(1)).squeeze(1)
            target = ldm_targets(energy, data.terminal, g_next, g_next, cfg.gamma)
            td_error = float((g_data - target).abs().mean())
            shares = fallback_shares(g_data, stats, cfg.threshold_ks)
            e_shares = {float(k): float((energy >= stats.threshold(k)).float().mean()) for k in cfg.threshold_ks}
        final: dict[str, float] = {
            "final/ldm/td_error": td_error,
            "final/ldm/g_minus_e": float((g_data - energy).mean()),
            "final/ldm/clipped_label_share": clipped_share,
            **{f"final/ldm/fallback_share_k{k:+g}": v for k, v in shares.items()},
            **{f"final/ldm/energy_share_k{k:+g}": v for k, v in e_shares.items()},
        }
        log.write(cfg.total_steps, final)
        with timer("write"):
            checkpoint = out / "ldm.safetensors"
            sha = save_checkpoint(
                checkpoint,
                kind="ldm",
                tensors=module_tensors(net, "ldm."),
                meta={
                    "config": cfg_dict, "config_hash": config_hash(cfg),
                    "model": {"latent_dim": int(latents.shape[1]), "n_actions": N_ACTIONS, "encoder": policy.encoder},
                    "datasets": hashes, "dataset_episode_seeds": episode_ranges(data.episode), "parents": parents,
                    "seed": seed, "steps": cfg.total_steps,
                    "energy_stats": {"m": stats.m, "sigma": stats.sigma, "e_min": stats.e_min, "e_max": stats.e_max},
                    "label_clip": [lo, hi], "final_metrics": final, "manifest": manifest,
                },
            )  # fmt: skip
            log.close()
            clear_resume_state(resume_dir)
    wall = time.perf_counter() - start_time
    logger.info("trained LDM in %.1f s: %s", wall, checkpoint)
    return LDMTrainResult(
        checkpoint=checkpoint, sha256=sha, steps=cfg.total_steps, stats=stats, label_clip=(lo, hi),
        td_error=td_error, fallback_shares=shares, energy_shares=e_shares, wall_time_s=wall,
        timing_s=timer.as_dict(), metrics_path=out / "metrics.parquet", recording_path=out / "train.rrd",
    )  # fmt: skip
