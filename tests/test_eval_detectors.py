"""Detector measurement: labels, AUROC / AP against known answers, the bootstrap, TTC, the benchmark end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from fakes import synthetic_transitions, train_tiny_models

from crowdlens.config import DetectorConfig, SimConfig
from crowdlens.errors import CrowdlensError
from crowdlens.eval.detectors import (
    BOOTSTRAP_CHUNK,
    EpisodeResamples,
    auroc,
    average_precision,
    bootstrap_rankings,
    collision_labels,
    roc_curve,
    share_to_catch,
)
from crowdlens.experiments.detectors import DetectorModels, benchmark_detectors
from crowdlens.sim.geometry import time_to_collision


def test_a_collision_at_step_t_marks_exactly_the_h_steps_before_it() -> None:
    # Episode 0: 10 decisions, ends in a collision at state index 10; episode 1: 6 decisions, success.
    labels = collision_labels(np.array([10, 6]), np.array([True, False]), horizon=4)
    assert labels.tolist() == [False] * 6 + [True] * 4 + [False] * 6
    # A horizon longer than the episode marks all of it.
    assert collision_labels(np.array([3]), np.array([True]), horizon=8).tolist() == [True] * 3
    with pytest.raises(ValueError):
        collision_labels(np.array([3]), np.array([True]), horizon=0)


def test_auroc_and_ap_on_known_answers() -> None:
    labels = np.array([True, False, True, False])
    assert auroc(np.array([4.0, 3.0, 2.0, 1.0]), labels) == pytest.approx(0.75)  # 3 of 4 pairs ordered
    assert auroc(np.array([1.0, 1.0, 1.0, 1.0]), labels) == pytest.approx(0.5)  # all tied
    assert auroc(np.array([9.0, 0.0, 8.0, 1.0]), labels) == pytest.approx(1.0)
    # AP: positives at ranks 1 and 3 → (1/1 + 2/3) / 2
    assert average_precision(np.array([4.0, 3.0, 2.0, 1.0]), labels) == pytest.approx((1 + 2 / 3) / 2)
    assert np.isnan(auroc(np.array([1.0, 2.0]), np.array([True, True])))
    fpr, tpr = roc_curve(np.array([4.0, 3.0, 2.0, 1.0]), labels)
    assert fpr.tolist() == [0.0, 0.0, 0.5, 0.5, 1.0] and tpr.tolist() == [0.0, 0.5, 0.5, 1.0, 1.0]


def test_auroc_equals_the_pairwise_definition_on_random_scores() -> None:
    rng = np.random.default_rng(3)
    scores = np.round(rng.normal(size=400), 1)  # many ties
    labels = rng.random(400) < 0.2
    pos, neg = scores[labels], scores[~labels]
    pairwise = np.mean((pos[:, None] > neg[None, :]) + 0.5 * (pos[:, None] == neg[None, :]))
    assert auroc(scores, labels) == pytest.approx(pairwise)


def test_share_to_catch_and_the_bootstrap() -> None:
    scores = np.arange(10.0)
    labels = scores >= 7  # positives 7, 8, 9
    assert share_to_catch(scores, labels, 1.0) == pytest.approx(0.3)
    assert share_to_catch(scores, labels, 0.5) == pytest.approx(0.2)  # catching 2 of 3 flags 8 and 9
    rng = np.random.default_rng(0)
    noisy = rng.normal(size=2000) + 1.5 * (rng.random(2000) < 0.3)
    noisy_labels = noisy > 0.8
    resamples = EpisodeResamples.draw(np.full(100, 20), 200, np.random.default_rng(1))
    weights = resamples.weights()
    assert weights.shape == (200, 2000) and np.all(weights.sum(axis=1) == 2000)
    (found,) = bootstrap_rankings(noisy, [noisy_labels], resamples)
    assert found.auroc.lo <= found.auroc.value <= found.auroc.hi and found.auroc.hi - found.auroc.lo < 0.05
    assert found.ap.lo <= found.ap.value <= found.ap.hi


def test_the_bootstrap_gives_the_draws_of_the_weighted_statistics_exactly() -> None:
    # Ties (rounded scores), unequal episodes, several label sets and 200 resamples in 4 chunks (the
    # last one short): each interval is the percentiles of the statistic over resamples.weights(), bit for bit.
    rng = np.random.default_rng(5)
    lengths = rng.integers(5, 40, size=60)
    scores = np.round(rng.normal(size=int(lengths.sum())), 2)
    label_sets = [scores + rng.normal(size=scores.size) > cut for cut in (0.5, 1.0, 2.5)]
    resamples = EpisodeResamples.draw(lengths, 200, np.random.default_rng(6))
    assert resamples.counts.shape[0] > BOOTSTRAP_CHUNK
    found = bootstrap_rankings(scores, label_sets, resamples)
    for labels, intervals in zip(label_sets, found, strict=True):
        for statistic, interval in ((auroc, intervals.auroc), (average_precision, intervals.ap)):
            draws = statistic(scores, labels, resamples.weights())
            lo, hi = np.percentile(draws[np.isfinite(draws)], [2.5, 97.5])
            assert (interval.value, interval.lo, interval.hi) == (statistic(scores, labels), lo, hi)


def test_time_to_collision_by_hand() -> None:
    # two unit discs 3 m apart closing at 1 m/s touch after 1 s; moving apart never; overlapping now: 0
    rel = np.array([[3.0, 0.0], [3.0, 0.0], [0.5, 0.0], [3.0, 5.0]])
    vel = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    ttc = time_to_collision(rel, vel, np.full(4, 2.0))
    assert ttc[0] == pytest.approx(1.0) and np.isinf(ttc[1]) and ttc[2] == 0.0 and np.isinf(ttc[3])


def test_the_benchmark_end_to_end(tmp_path: Path) -> None:
    data = synthetic_transitions(8, n_humans=3, max_steps=20, seed=2)
    tiny = train_tiny_models(tmp_path, data, ensemble_seed=5)
    cfg = DetectorConfig(sim=SimConfig(n_humans=8), episodes=40, horizons=(4, 8), bootstrap=50)
    models = DetectorModels(policy=tiny.policy, ldms={"g": tiny.ldm}, flows={"e": tiny.flow}, ensemble=tiny.ensemble)
    outcome = benchmark_detectors(cfg, models, tmp_path / "det")
    results = pl.read_parquet(outcome.out_dir / "detectors.parquet")
    assert set(results["detector"]) == {"ldm:g", "energy:e", "esm_novelty", "neg_ttc", "neg_distance"}
    assert set(results["horizon_steps"]) == {4, 8}
    assert ((results["auroc_lo"] <= results["auroc"]) & (results["auroc"] <= results["auroc_hi"])).all()
    scores = pl.read_parquet(outcome.out_dir / "scores.parquet")
    lengths = scores.group_by("episode_seed").len()
    assert scores.height == lengths["len"].sum() and lengths.height == 40
    # labels are recomputed from the outcomes the table holds
    per_episode = scores.group_by("episode_seed", maintain_order=True).agg(pl.len(), pl.col("outcome").first())
    expected = collision_labels(per_episode["len"].to_numpy(), (per_episode["outcome"] == "collision").to_numpy(), 4)
    assert scores["label_h4"].to_list() == expected.tolist()
    assert (outcome.out_dir / "roc.png").read_bytes()[:4] == b"\x89PNG"
    manifest = json.loads((outcome.out_dir / "manifest.json").read_text())
    assert manifest["config"]["detectors"]["episodes"] == 40 and set(manifest["config"]["models"]) == {
        "policy",
        "ldm:g",
        "flow:e",
        "ensemble",
    }
    with pytest.raises(CrowdlensError, match="already exists"):
        benchmark_detectors(cfg, models, tmp_path / "det")
