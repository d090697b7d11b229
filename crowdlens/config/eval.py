"""How methods are evaluated: the environment, the test episodes and what is written.

A method's own parameters (thresholds, fallback gains) live on its spec in
``crowdlens.eval.methods``; ``EvalConfig`` is everything else about a run.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from crowdlens.config.sim import SimConfig

RecordMode = Literal["all", "failures", "none"]
RECORD_MODES: tuple[str, ...] = typing.get_args(RecordMode)
RobotPolicyName = Literal["orca", "force"]

DEFAULT_EVAL_SEED = 100_000
"""Test episodes start here, far from the dataset seeds (0, 1, … by default)."""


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
        if self.seed < 0:
            raise ValueError("seed must be non-negative")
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
        if self.seed < 0:
            raise ValueError("seed must be non-negative")
