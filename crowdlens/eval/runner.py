"""Roll a method over a fixed list of episode seeds, all episodes stepping as one batch.

CT (calculation time per decision, as in the paper) is what a robot would see: the latency of
one decision for one state at batch 1. It is timed separately from the batched run, on a
sample of the run's own states (``ct_samples`` per episode), after a warm-up.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SimConfig
from crowdlens.eval.records import EvalEpisode
from crowdlens.seeding import named_rng
from crowdlens.sim.observe import JointObservation
from crowdlens.sim.rollout import Controller, run_batch_traced

CT_WARMUP = 20


def time_decisions(controller: Controller, states: Sequence[JointObservation]) -> NDArray[np.float64]:
    """Latency (ms) of ``controller`` on each single-state observation, after a warm-up."""
    for obs in states[:CT_WARMUP]:
        controller(obs)
    latencies = np.empty(len(states))
    for i, obs in enumerate(states):
        start = time.perf_counter_ns()
        controller(obs)
        latencies[i] = (time.perf_counter_ns() - start) / 1e6
    return latencies


def _single_state(robot: NDArray[np.float64], humans: NDArray[np.float64]) -> JointObservation:
    return JointObservation(robot=robot[None], humans=humans[None], human_mask=np.ones((1, humans.shape[0]), dtype=bool))


@dataclass(frozen=True, slots=True)
class RunResult:
    """The episodes of a run and the wall time of its batched rollout (s)."""

    episodes: list[EvalEpisode]
    rollout_seconds: float
    ct_seconds: float


def run_method(
    sim: SimConfig,
    method: str,
    controller: Controller,
    episode_seeds: Sequence[int] | NDArray[np.integer],
    *,
    novelty_threshold: float | None = None,
    batch_size: int = 500,
    ct_samples: int = 4,
    ct_seed: int = 0,
    on_episode_end: Callable[[int], None] | None = None,
) -> RunResult:
    """Evaluate ``controller`` on the episodes of ``episode_seeds``.

    Args:
        sim: simulator settings of the evaluation scenario.
        method: the method's name (kept in each episode).
        controller: batched controller (see ``crowdlens.eval.controllers``).
        episode_seeds: seeds of the test episodes.
        novelty_threshold: recorded in each episode (NaN if None).
        batch_size: episodes stepped together.
        ct_samples: states per episode timed at batch 1 for CT (0: no timing).
        ct_seed: seed of the choice of timed states.
        on_episode_end: progress callback (number of episodes that just ended).
    """
    seeds = np.asarray(episode_seeds, dtype=np.int64)
    start = time.perf_counter()
    traced = []
    for first in range(0, len(seeds), batch_size):
        traced.extend(run_batch_traced(sim, controller, seeds[first : first + batch_size], on_episode_end=on_episode_end))
    rollout_seconds = time.perf_counter() - start

    start = time.perf_counter()
    rng = named_rng(ct_seed, "ct-states")
    samples: list[tuple[int, JointObservation]] = []
    for index, (record, _) in enumerate(traced):
        for t in rng.choice(record.length, size=min(ct_samples, record.length), replace=False):
            samples.append((index, _single_state(record.robot[t], record.humans[t])))
    latencies = time_decisions(controller, [obs for _, obs in samples]) if samples else np.zeros(0)
    owner = np.array([index for index, _ in samples], dtype=np.int64)
    ct_seconds = time.perf_counter() - start

    episodes = []
    for index, (record, trace) in enumerate(traced):
        latents = trace.get("latent")
        admissible = trace.get("admissible")
        episodes.append(
            EvalEpisode(
                record=record,
                method=method,
                ldm_value=trace["ldm_value"],
                delta=trace["delta"],
                novelty=trace["novelty"],
                novelty_threshold=np.nan if novelty_threshold is None else float(novelty_threshold),
                controller=trace["controller"],
                policy_action=trace["policy_action"],
                decision_ms=latencies[owner == index],
                latents=None if latents is None else latents.astype(np.float32),
                admissible=None if admissible is None or not (admissible >= 0).any() else admissible.astype(np.int16),
            )
        )
    return RunResult(episodes=episodes, rollout_seconds=rollout_seconds, ct_seconds=ct_seconds)
