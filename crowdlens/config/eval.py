"""How methods are evaluated: the environment, the test episodes and what is written.

A method's own parameters (thresholds, fallback gains) live on its spec in
``crowdlens.eval.methods``; ``EvalConfig`` is everything else about a run.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from crowdlens.config.core import check_seeds
from crowdlens.config.sim import SimConfig

RecordMode = Literal["all", "failures", "none"]
RECORD_MODES: tuple[str, ...] = typing.get_args(RecordMode)
RobotPolicyName = Literal["orca", "force"]

DEFAULT_EVAL_SEED = 100_000
"""Test episodes start here, far from the dataset seeds (0, 1, … by default)."""

SWEEP_METHODS: tuple[str, ...] = ("cql", "cql-ldm", "force")
"""The methods of a ``sweep`` without ``--methods``: Att-CQL, Att-CQL-LDM and the force-based policy (Table I's)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class EvalConfig:
    """One evaluation run of a method (``crowdlens evaluate``; one cell of a sweep)."""

    sim: SimConfig = field(default_factory=SimConfig)
    """The test environment (the paper's, with quantized human actions, unless overridden)."""
    episodes: int = 500
    """Test episodes [P §V.B: 500]."""
    seed: int = DEFAULT_EVAL_SEED
    """Episode i of the run has episode seed ``seed + i``; must not overlap the training data's."""
    record: RecordMode = "all"
    """Which episodes get a Rerun recording."""
    save_steps: bool = False
    """Write ``steps.parquet`` (per step: G, δ, novelty, controller, action)."""
    save_latents: bool = False
    """Write ``latents.parquet`` (the policy's latent h at every step) and ``trajectories.parquet``
    (every agent's position) for the recorded episodes — the material of the paper's Table III."""
    batch_size: int = 500
    """Episodes stepped together (results do not depend on it)."""
    ct_samples: int = 4
    """States per episode timed at batch 1 for CT."""
    threads: int = 1
    """torch threads; one thread gives the lowest batch-1 latency on this class of CPU."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError("episodes must be at least 1")
        check_seeds(self.seed, self.episodes)
        if self.record not in RECORD_MODES:
            raise ValueError(f"record must be one of {', '.join(RECORD_MODES)}")
        if self.batch_size < 1 or self.ct_samples < 0 or self.threads < 1:
            raise ValueError("batch_size and threads must be positive, ct_samples non-negative")


@dataclass(frozen=True, kw_only=True, slots=True)
class SimulateConfig:
    """``crowdlens simulate``: a rule-based robot over episodes, rates printed (a sanity check)."""

    sim: SimConfig = field(default_factory=SimConfig)
    policy: RobotPolicyName = "orca"
    """Robot policy: the ORCA expert (no safety space) or the social-force policy."""
    episodes: int = 200
    seed: int = 0
    """Episode i uses seed ``seed + i`` (the dataset seeds, by default)."""
    batch_size: int = 1024
    """Episodes stepped together (results do not depend on it)."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.batch_size < 1:
            raise ValueError("episodes and batch_size must be at least 1")
        check_seeds(self.seed, self.episodes)


CALIBRATION_SEED = 200_000
"""Calibration episodes start here: disjoint from the dataset seeds (0, 1, …) and the test seeds (100000 …)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class DetectorConfig:
    """``crowdlens detectors``: rank every detector's scores against the collisions that follow.

    Vanilla CQL drives ``episodes`` calibration episodes; each decision is labelled "a collision
    follows within H steps" for every H in ``horizons`` and scored by every detector
    (``crowdlens.eval.probe``).
    """

    sim: SimConfig = field(default_factory=SimConfig)
    """The environment (the paper's training scenario unless overridden)."""
    episodes: int = 500
    seed: int = CALIBRATION_SEED
    """Episode i has seed ``seed + i``: calibration seeds, never the test seeds."""
    horizons: tuple[int, ...] = (4, 8, 20)
    """Steps (of dt = 0.25 s: 1, 2 and 5 s) within which a collision makes a decision positive."""
    recall: float = 0.9
    """The share of positive decisions a threshold must catch for the reported fallback share."""
    bootstrap: int = 1000
    """Resamples of the episodes for the 95 % intervals."""
    batch_size: int = 500
    """Episodes stepped together (results do not depend on it)."""

    def __post_init__(self) -> None:
        if self.episodes < 2 or self.bootstrap < 1 or self.batch_size < 1:
            raise ValueError("episodes must be at least 2, bootstrap and batch_size positive")
        check_seeds(self.seed, self.episodes)
        if not self.horizons or min(self.horizons) < 1 or len(set(self.horizons)) < len(self.horizons):
            raise ValueError("horizons must be distinct positive step counts")
        if not 0.0 < self.recall <= 1.0:
            raise ValueError("recall must be in (0, 1]")


@dataclass(frozen=True, kw_only=True, slots=True)
class CalibrateConfig:
    """``crowdlens calibrate``: choose a detector's threshold on calibration episodes.

    The method drives ``episodes`` calibration episodes per measured threshold; the
    fallback-share rule and the bisection range use the detector's scores on the states of
    ``state_episodes`` ORCA demonstrations (held out: calibration seeds, the dataset's expert).
    """

    sim: SimConfig = field(default_factory=SimConfig)
    """The environment (the paper's training scenario unless overridden)."""
    episodes: int = 500
    seed: int = CALIBRATION_SEED
    """Episode i has seed ``seed + i``: calibration seeds, never the test or dataset seeds."""
    iterations: int = 7
    """Bisection steps after the two ends (the range shrinks 2⁷ = 128-fold)."""
    state_episodes: int = 200
    """ORCA demonstrations whose states give the in-distribution scores."""
    batch_size: int = 500
    """Episodes stepped together (results do not depend on it)."""
    threads: int = 1
    """torch threads."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.state_episodes < 1 or self.batch_size < 1 or self.threads < 1:
            raise ValueError("episodes, state_episodes, batch_size and threads must be at least 1")
        if self.iterations < 0:
            raise ValueError("iterations must be non-negative")
        check_seeds(self.seed, max(self.episodes, self.state_episodes))
