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
``train/flow/grad_norm`` (mean since the last row); at the end ``final/flow/{train_nll,
heldout_nll, m, sigma, heldout_mean_energy}`` of the kept state.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from crowdlens.config import FlowConfig
from crowdlens.data.transitions import TransitionArrays
from crowdlens.models.build import build_flow
from crowdlens.models.flow import LatentFlow
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.train.artifacts import EnergyStats, LoadedPolicy, ModelDims, load_policy, parent_of
from crowdlens.train.checkpoint import load_module_tensors, module_tensors
from crowdlens.train.features import (
    CHUNK_SIZE,
    batch_indices,
    dataset_latents,
    episode_ranges,
    episode_split,
    in_chunks,
    stream_seed,
    torch_init_scope,
    transition_tensors,
)
from crowdlens.train.loop import LoopState, Schedule, TrainingRun, TrainResult
from crowdlens.train.sinks import MetricSink, PhaseTimer

STREAM_JITTER = "flow_jitter"


# --------------------------------------------------------------------------- functional core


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


def mean_nll(flow: LatentFlow, latents: Tensor, actions: Tensor) -> float:
    """−mean log p(h | a) over pairs (nats), in no-grad chunks."""
    index = torch.arange(latents.shape[0])
    return float(in_chunks(lambda idx: -flow.log_prob(latents[idx], actions[idx]), index, CHUNK_SIZE).mean())


# --------------------------------------------------------------------------- the step


class FlowTraining:
    """Maximum likelihood on jittered standardized latents with held-out early stopping."""

    status_keys: tuple[str, ...] = ("train/flow/nll_batch", "train/flow/heldout_nll")

    def __init__(
        self,
        flow: LatentFlow,
        cfg: FlowConfig,
        *,
        seed: int,
        z_train: Tensor,
        a_train: Tensor,
        h_held: Tensor,
        a_held: Tensor,
        timer: PhaseTimer,
    ) -> None:
        self.flow, self.cfg, self.seed, self.timer = flow, cfg, seed, timer
        self.z_train, self.a_train, self.h_held, self.a_held = z_train, a_train, h_held, a_held
        self.optimizer = torch.optim.Adam(flow.parameters(), lr=cfg.lr, fused=True)
        # the batch loss is in z units; adding Σ log s puts it in h units like the held-out NLL
        self.log_det_std = float(torch.log(flow.latent_std).sum())
        self.best_state = copy.deepcopy(flow.state_dict())
        self.best_nll, self.best_step, self.bad_evals = math.inf, 0, 0

    def update(self, step: int) -> Mapping[str, Tensor]:
        cfg = self.cfg
        with self.timer("sample"):
            idx = batch_indices(self.seed, step, int(self.z_train.shape[0]), cfg.batch_size)
            z = self.z_train[idx]
            if cfg.jitter > 0:
                noise_gen = torch.Generator().manual_seed(stream_seed(self.seed, STREAM_JITTER, step))
                z = z + cfg.jitter * torch.randn(z.shape, generator=noise_gen)
            for group in self.optimizer.param_groups:
                group["lr"] = cosine_lr(step, cfg.max_steps, cfg.lr, cfg.lr_final)
        with self.timer("forward"):
            loss = flow_nll(self.flow, z, self.a_train[idx])
        with self.timer("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with self.timer("optimizer"):
            grad_norm = torch.nn.utils.clip_grad_norm_(self.flow.parameters(), cfg.grad_clip_norm)
            self.optimizer.step()
        return {"loss": loss.detach(), "grad_norm": grad_norm.detach()}

    def log_row(self, step: int, means: dict[str, float]) -> dict[str, float]:
        with self.timer("eval"):
            self.flow.eval()
            held = mean_nll(self.flow, self.h_held, self.a_held)
            self.flow.train()
        if held < self.best_nll:
            self.best_nll, self.best_step, self.bad_evals = held, step, 0
            self.best_state = copy.deepcopy(self.flow.state_dict())
        else:
            self.bad_evals += 1
        return {
            "train/flow/nll_batch": means["loss"] + self.log_det_std,
            "train/flow/heldout_nll": held,
            "train/flow/best_heldout_nll": self.best_nll,
            "train/flow/lr": self.optimizer.param_groups[0]["lr"],
            "train/flow/grad_norm": means["grad_norm"],
        }

    def stopped(self) -> bool:
        return self.bad_evals >= self.cfg.patience

    def state(self) -> LoopState:
        best = {f"best.{k}": v.detach().clone().contiguous() for k, v in self.best_state.items()}
        return LoopState(
            tensors={**module_tensors(self.flow, "flow."), **best},
            optimizer=self.optimizer.state_dict(),
            extra={"best_nll": self.best_nll, "best_step": self.best_step, "bad_evals": self.bad_evals},
        )

    def restore(self, state: LoopState) -> None:
        load_module_tensors(self.flow, state.tensors, "flow.")
        self.best_state = {k[len("best.") :]: v for k, v in state.tensors.items() if k.startswith("best.")}
        self.optimizer.load_state_dict(state.optimizer)
        self.best_nll = float(state.extra["best_nll"])
        self.best_step, self.bad_evals = int(state.extra["best_step"]), int(state.extra["bad_evals"])


# --------------------------------------------------------------------------- training shell


def train_flow(
    policy_checkpoint: str | Path,
    transitions: TransitionArrays,
    cfg: FlowConfig,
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
    """Fit the flow on the frozen policy's latents; write ``flow.safetensors`` and the metrics.

    Args:
        policy_checkpoint: the ``policy`` checkpoint whose encoder defines h.
        transitions: the offline dataset (the policy's training set).
        cfg: hyperparameters.
        seed: root seed (split, initialisation, batches, jitter).
        out_dir: run directory.
        dataset_hashes: dataset file name → sha256.
        dataset_environments: dataset file name → its simulator config (``LoadedDataset.environments``),
            recorded in the checkpoint.
        resume: continue from the saved state if present.
        progress: progress bar on stderr.
        sinks: extra metric sinks.
        threads: torch threads (None: the free cores).

    Raises:
        CrowdlensError: bad checkpoint, dataset or resume state.
    """
    policy: LoadedPolicy = load_policy(policy_checkpoint)
    run = TrainingRun(
        kind="flow",
        out_dir=out_dir,
        config=cfg,
        seed=seed,
        datasets=dataset_hashes,
        dataset_environments=dataset_environments,
        parents={"policy": parent_of(policy.checkpoint)},
        resume=resume,
        progress=progress,
        sinks=sinks,
        threads=threads,
    )
    with run:
        with run.phase("latents"):
            data = transition_tensors(transitions, policy.config.gamma)
            latents = dataset_latents(policy.net, data.obs, data.mask)  # (M, D)
        train_mask, held_mask = episode_split(data.episode, cfg.heldout_fraction, seed)
        mean, std = latent_standardization(latents[train_mask], cfg.min_std)
        with torch_init_scope(seed):
            flow = build_flow(latents.shape[1], cfg)
        flow.set_statistics(mean, std, action_log_prior(data.action[train_mask], N_ACTIONS))
        algo = FlowTraining(
            flow,
            cfg,
            seed=seed,
            z_train=flow.standardize(latents[train_mask]),
            a_train=data.action[train_mask],
            h_held=latents[held_mask],
            a_held=data.action[held_mask],
            timer=run.timer,
        )
        steps = run.fit(algo, Schedule(cfg.max_steps, cfg.eval_every, cfg.eval_every))

        flow.load_state_dict(algo.best_state)
        flow.eval()
        with run.phase("labels"):
            energies = dataset_energies(flow, latents, data.action)
            stats = EnergyStats.of(energies[train_mask])
            final = {
                "final/flow/train_nll": mean_nll(flow, latents[train_mask], data.action[train_mask]),
                "final/flow/heldout_nll": mean_nll(flow, latents[held_mask], data.action[held_mask]),
                "final/flow/m": stats.m,
                "final/flow/sigma": stats.sigma,
                "final/flow/heldout_mean_energy": float(energies[held_mask].mean()),
            }
        run.log.write(steps, final)
        meta = run.describe(
            model=ModelDims(latent_dim=int(latents.shape[1]), n_actions=N_ACTIONS, encoder=policy.encoder),
            steps=steps,
            dataset_episode_seeds=episode_ranges(data.episode),
            final_metrics=final,
            energy=stats,
            heldout_episodes=tuple(sorted(int(e) for e in torch.unique(data.episode[held_mask]).tolist())),
            best_step=algo.best_step,
        )
        return run.finish(
            module_tensors(flow, "flow."),
            meta,
            summary_keys=("final/flow/train_nll", "final/flow/heldout_nll", "final/flow/m", "final/flow/sigma"),
        )
