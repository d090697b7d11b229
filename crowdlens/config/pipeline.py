"""``crowdlens reproduce`` and ``crowdlens quickstart``: everything the pipeline does, in one config.

``PipelineConfig()`` is the paper's protocol (§V); ``quickstart_config()`` the small version
that runs in a few minutes. Both are embedded in ``reproduce.json``.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field, replace
from typing import Literal

from crowdlens.config.data import GenerateConfig
from crowdlens.config.eval import CalibrateConfig, DetectorConfig, EvalConfig
from crowdlens.config.train import CQLConfig, FlowConfig, LDMConfig, TrainSettings

Protocol = Literal["paper", "quickstart"]
PROTOCOLS: tuple[str, ...] = typing.get_args(Protocol)
RUN_DIRECTORIES: dict[Protocol, str] = {"paper": "runs/paper", "quickstart": "runs/quickstart"}
"""The run directory of ``reproduce`` (the paper's protocol) and ``quickstart`` without ``--out``."""


@dataclass(frozen=True, kw_only=True, slots=True)
class PipelineConfig:
    """The stages of a run: dataset → trainings → evaluation cells → report."""

    protocol: Protocol = "paper"
    """``paper`` (every cell of Tables I–II, Figs. 3–5 and the ablation) or ``quickstart`` (Att-CQL,
    Att-CQL-LDM with the default detector, Force)."""
    dataset: GenerateConfig = field(default_factory=GenerateConfig)
    """The demonstrations (paper: 500 ORCA episodes of 4-human circle crossing)."""
    cql: CQLConfig = field(default_factory=CQLConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    ldm: LDMConfig = field(default_factory=LDMConfig)
    """The default LDM (its defaults were chosen on calibration seeds: ``reports/calibration/``)."""
    paper_ldm: LDMConfig = field(default_factory=lambda: LDMConfig(backup="min"))
    """The paper's LDM (eq. 11: the max backup over min_a' G'), trained beside the default for the
    "paper setting" rows, the k sweeps of Figs. 4–5 and the ablation (only when a cell needs it)."""
    train: TrainSettings = field(default_factory=TrainSettings)
    """Encoder-independent training settings (seeds, ensemble size, threads)."""
    ensemble_reuses_policy: bool = True
    """Each training seed's ensemble takes that seed's policy as member 0 and trains the other
    ``train.ensemble_members`` − 1 (``crowdlens train ensemble --policy``). Every member is an
    independent draw of the same CQL training, so the ensemble is a fair one, and the policy is
    not trained twice: a quarter of the ensemble's training time, ≈ 150 s of one core per seed
    [MEAS]. False trains every member afresh."""
    training_seeds: int = 3
    """Every learned model is trained with this many seeds: ``train.seed + i`` for i < training_seeds
    (ensemble i: the policy of seed i and trained members from ``train.ensemble_seed + i·(ensemble_members − 1)``,
    or ``+ i·ensemble_members`` without ``ensemble_reuses_policy``), and every learned cell
    is evaluated once per seed; the report shows the mean ± std over the seeds."""
    detectors: DetectorConfig | None = field(default_factory=DetectorConfig)
    """The detector benchmark of each seed's SARL models (``crowdlens detectors``); None skips it."""
    calibration: CalibrateConfig = field(default_factory=CalibrateConfig)
    """How each training seed's calibrated detectors choose their threshold (``crowdlens calibrate``
    on calibration episodes, seeds disjoint from the data and test seeds)."""
    target_cr: float = 0.04
    """The calibrated detectors' collision rate on the calibration episodes: at most this (the
    shipped models' target, a point below Table I's 0.05)."""
    eval: EvalConfig = field(default_factory=lambda: EvalConfig(record="failures", ct_samples=1))
    """Settings of every evaluation cell (the cells' scenario and crowd size replace ``eval.sim``'s;
    the Table III cells always record every episode with latents and steps). One timed decision
    per episode gives each cell's CT 500 samples and took 21 % of the evaluation time at 4 [MEAS]."""

    def __post_init__(self) -> None:
        if self.training_seeds < 1:
            raise ValueError("training_seeds must be at least 1")
        if not 0.0 <= self.target_cr <= 1.0:
            raise ValueError(f"target_cr is a rate in [0, 1], got {self.target_cr}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {self.protocol!r}; choose one of {', '.join(PROTOCOLS)}")


def quickstart_config(*, tiny: bool = False) -> PipelineConfig:
    """The quickstart: a small dataset and short training, 3–6 min on 2 cores by the hour (``tiny``: seconds, for tests)."""
    base = PipelineConfig()
    if tiny:
        ldm = replace(base.ldm, n_steps=40, warm_start_steps=10, log_every=10, checkpoint_every=20, batch_size=32)
        return replace(
            base,
            protocol="quickstart",
            dataset=replace(base.dataset, episodes=12, viz_topics=False),
            cql=replace(base.cql, n_steps=40, log_every=10, checkpoint_every=20, target_update_interval=10, batch_size=32),
            flow=replace(base.flow, max_steps=20, eval_every=10, batch_size=64),
            ldm=ldm,
            paper_ldm=replace(ldm, backup="min"),
            eval=replace(base.eval, episodes=6, record="all"),
            training_seeds=2,  # exercises the seed aggregation end to end
            detectors=DetectorConfig(episodes=12, bootstrap=20),
            calibration=replace(base.calibration, episodes=6, state_episodes=4, iterations=1),
        )
    ldm = replace(base.ldm, n_steps=3_000, warm_start_steps=1_000)
    return replace(
        base,
        protocol="quickstart",
        dataset=replace(base.dataset, episodes=300),
        cql=replace(base.cql, n_steps=4_000),
        flow=replace(base.flow, max_steps=400),
        ldm=ldm,
        paper_ldm=replace(ldm, backup="min"),
        eval=replace(base.eval, episodes=200, record="all"),
        training_seeds=1,
        detectors=DetectorConfig(episodes=200, bootstrap=200),
        calibration=replace(base.calibration, episodes=200, state_episodes=100),
    )
