"""``crowdlens detectors``: does a detector rank risky decisions above safe ones? Measured before any threshold.

A run directory holds ``scores.parquet`` (one row per decision: its labels for every horizon and
every detector's score), ``detectors.parquet`` (per detector and horizon: AUROC and AP with
their 95 % episode-bootstrap intervals, and the fallback share that catches ``recall`` of the
positive decisions), ``roc.png`` and ``manifest.json``. It is assembled in a temporary sibling
directory and renamed into place.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from matplotlib.figure import Figure

from crowdlens.config import DetectorConfig, config_hash, to_dict
from crowdlens.errors import CrowdlensError
from crowdlens.eval.detectors import EpisodeResamples, auroc, bootstrap_rankings, collision_labels, roc_curve, share_to_catch
from crowdlens.eval.metrics import MANIFEST_KEY, write_parquet_atomic
from crowdlens.eval.probe import DetectorProbe
from crowdlens.experiments.evaluate import check_seed_overlap
from crowdlens.locks import owned_path
from crowdlens.provenance import build_manifest, staged_directory
from crowdlens.seeding import episode_seeds, named_rng
from crowdlens.sim.dynamics import Event
from crowdlens.sim.rollout import run_batch_traced
from crowdlens.train.artifacts import load_ensemble, load_flow, load_ldm, load_policy
from crowdlens.train.checkpoint import Checkpoint
from crowdlens.train.resources import torch_threads
from crowdlens.viz import plots

ROC_PNG = "roc.png"
RESULTS_SCHEMA = pl.Schema(
    {
        "detector": pl.String,
        "horizon_steps": pl.Int16,
        "horizon_s": pl.Float32,
        "positives": pl.Int64,
        "decisions": pl.Int64,
        "auroc": pl.Float64,
        "auroc_lo": pl.Float64,
        "auroc_hi": pl.Float64,
        "ap": pl.Float64,
        "ap_lo": pl.Float64,
        "ap_hi": pl.Float64,
        "base_rate": pl.Float64,
        "fallback_share_at_recall": pl.Float64,
    }
)
"""Schema of ``detectors.parquet``: one row per (detector, horizon). ``base_rate`` is the share of
positive decisions (the AP of a random score); ``fallback_share_at_recall`` the share of all
decisions a threshold flags when it catches ``recall`` of the positives."""


@dataclass(frozen=True, slots=True)
class DetectorModels:
    """The checkpoints of a benchmark: the acting policy and the detectors built on it (name → file)."""

    policy: Path
    ldms: Mapping[str, Path]
    flows: Mapping[str, Path]
    ensemble: Path | None = None

    def files(self) -> list[tuple[str, Path]]:
        """(kind, path) of each checkpoint given."""
        detectors = [("ldm", path) for path in self.ldms.values()] + [("flow", path) for path in self.flows.values()]
        return [("policy", self.policy), *detectors, *([("ensemble", self.ensemble)] if self.ensemble is not None else [])]


@dataclass(frozen=True, slots=True)
class DetectorOutcome:
    out_dir: Path
    results: pl.DataFrame
    seconds: float


def _probe(models: DetectorModels) -> tuple[DetectorProbe, list[Checkpoint]]:
    policy = load_policy(models.policy)
    ldms = {name: load_ldm(path, policy=policy.checkpoint) for name, path in models.ldms.items()}
    flows = {name: load_flow(path, policy=policy.checkpoint) for name, path in models.flows.items()}
    ensemble = load_ensemble(models.ensemble) if models.ensemble is not None else None
    checkpoints = [policy.checkpoint, *(m.checkpoint for m in ldms.values()), *(f.checkpoint for f in flows.values())]
    if ensemble is not None:
        checkpoints.append(ensemble.checkpoint)
    probe = DetectorProbe(
        policy=policy.net,
        ldms={name: m.net for name, m in ldms.items()},
        flows={name: f.flow for name, f in flows.items()},
        ensemble=ensemble.members if ensemble is not None else (),
    )
    return probe, checkpoints


def scores_frame(cfg: DetectorConfig, probe: DetectorProbe, on_episode_end: Callable[[int], None] | None = None) -> pl.DataFrame:
    """Roll vanilla CQL over the calibration episodes; one row per decision with labels and scores."""
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    traced = []
    for first in range(0, len(seeds), cfg.batch_size):
        traced += run_batch_traced(cfg.sim, probe, seeds[first : first + cfg.batch_size], on_episode_end=on_episode_end)
    lengths = np.array([record.length for record, _ in traced], dtype=np.int64)
    collided = np.array([record.outcome == "collision" for record, _ in traced])
    columns: dict[str, object] = {
        "episode_seed": np.repeat([record.episode_seed for record, _ in traced], lengths),
        "step": np.concatenate([np.arange(n, dtype=np.int32) for n in lengths]),
        "outcome": np.repeat([record.outcome for record, _ in traced], lengths),
        "collision_event": np.concatenate([record.events == Event.COLLISION for record, _ in traced]),
    }
    for h in cfg.horizons:
        columns[f"label_h{h}"] = collision_labels(lengths, collided, h)
    for name in traced[0][1]:
        columns[f"score:{name}"] = np.concatenate([trace[name] for _, trace in traced]).astype(np.float64)
    return pl.DataFrame(columns)


def detector_results(cfg: DetectorConfig, scores: pl.DataFrame) -> pl.DataFrame:
    """AUROC, AP (with intervals) and the fallback share at ``recall``, per detector and horizon."""
    lengths = scores.group_by("episode_seed", maintain_order=True).len()["len"].to_numpy()
    resamples = EpisodeResamples.draw(lengths, cfg.bootstrap, named_rng(cfg.seed, "detector-bootstrap"))
    rows = []
    for column in [c for c in scores.columns if c.startswith("score:")]:
        values = scores[column].to_numpy()
        label_sets = [scores[f"label_h{h}"].to_numpy() for h in cfg.horizons]
        for h, labels, found in zip(cfg.horizons, label_sets, bootstrap_rankings(values, label_sets, resamples), strict=True):
            a, p = found.auroc, found.ap
            rows.append(
                {
                    "detector": column.removeprefix("score:"),
                    "horizon_steps": h,
                    "horizon_s": h * cfg.sim.dt,
                    "positives": int(labels.sum()),
                    "decisions": int(labels.size),
                    "auroc": a.value,
                    "auroc_lo": a.lo,
                    "auroc_hi": a.hi,
                    "ap": p.value,
                    "ap_lo": p.lo,
                    "ap_hi": p.hi,
                    "base_rate": float(labels.mean()),
                    "fallback_share_at_recall": share_to_catch(values, labels, cfg.recall),
                }
            )
    return pl.DataFrame(rows, schema=RESULTS_SCHEMA, orient="row")


def roc_figure(cfg: DetectorConfig, scores: pl.DataFrame) -> Figure:
    """ROC curves of every detector, one panel per horizon."""
    panels = []
    for h in cfg.horizons:
        labels = scores[f"label_h{h}"].to_numpy()
        curves = []
        for column in [c for c in scores.columns if c.startswith("score:")]:
            fpr, tpr = roc_curve(scores[column].to_numpy(), labels)
            curves.append(
                plots.RocCurve(name=column.removeprefix("score:"), fpr=fpr, tpr=tpr, auroc=float(auroc(scores[column].to_numpy(), labels)))
            )
        panels.append(plots.RocPanel(title=f"collision within {h} steps ({h * cfg.sim.dt:g} s)", curves=tuple(curves)))
    return plots.roc_figure(panels)


def benchmark_detectors(
    cfg: DetectorConfig,
    models: DetectorModels,
    out_dir: str | Path,
    *,
    on_episode_end: Callable[[int], None] | None = None,
    threads: int = 1,
) -> DetectorOutcome:
    """Run the benchmark and write its directory (see the module docstring).

    Raises:
        CrowdlensError: the out directory exists or another run is writing it, a checkpoint is
            missing or built on another policy, or the calibration seeds overlap a model's
            training episodes.
    """
    final = Path(out_dir)
    with owned_path(final):  # held from the check to the rename: a second run of this --out is refused at once
        if os.path.lexists(final):
            raise CrowdlensError(f"{final} already exists; choose another --out or remove it")
        return _benchmark_into(final, cfg, models, on_episode_end=on_episode_end, threads=threads)


def _benchmark_into(
    final: Path, cfg: DetectorConfig, models: DetectorModels, *, on_episode_end: Callable[[int], None] | None, threads: int
) -> DetectorOutcome:
    """:func:`benchmark_detectors` once ``final`` is held and absent."""
    start = time.perf_counter()
    probe, checkpoints = _probe(models)
    check_seed_overlap(cfg.seed, cfg.episodes, checkpoints)
    inputs = {c.path.name: c.sha256 for c in checkpoints}
    with torch_threads(threads):
        scores = scores_frame(cfg, probe, on_episode_end)
    if not scores["collision_event"].any():
        raise CrowdlensError("no calibration episode ends in a collision: nothing to detect; use more --episodes")
    results = detector_results(cfg, scores)
    # Models by name and content: the run is identified by what it read, not where it read it.
    named = {
        "policy": models.policy,
        **{f"ldm:{k}": v for k, v in models.ldms.items()},
        **{f"flow:{k}": v for k, v in models.flows.items()},
    }
    if models.ensemble is not None:
        named["ensemble"] = models.ensemble
    by_path = {c.path.resolve(): c.sha256 for c in checkpoints}
    identity = {"detectors": to_dict(cfg), "models": {name: by_path[Path(path).resolve()] for name, path in named.items()}}
    manifest = build_manifest(kind="detectors", config=identity, config_hash=config_hash(identity), seed=cfg.seed, inputs=inputs)
    metadata = {MANIFEST_KEY: json.dumps(manifest, sort_keys=True)}
    with staged_directory(final) as staging:
        write_parquet_atomic(scores, staging / "scores.parquet", metadata)
        write_parquet_atomic(results, staging / "detectors.parquet", metadata)
        plots.save_png(roc_figure(cfg, scores), staging / ROC_PNG)
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        staging.rename(final)
    return DetectorOutcome(out_dir=final, results=results, seconds=time.perf_counter() - start)


def format_results(results: pl.DataFrame, horizons: Sequence[int] | None = None) -> str:
    """A plain-text table: one line per detector and horizon."""
    lines = ["detector                 H[steps]  AUROC [95% CI]          AP [95% CI]             base   share@recall"]
    for row in results.iter_rows(named=True):
        if horizons is not None and row["horizon_steps"] not in horizons:
            continue
        lines.append(
            f"{row['detector']:<24} {row['horizon_steps']:>8}  "
            f"{row['auroc']:.3f} [{row['auroc_lo']:.3f}, {row['auroc_hi']:.3f}]   "
            f"{row['ap']:.3f} [{row['ap_lo']:.3f}, {row['ap_hi']:.3f}]   "
            f"{row['base_rate']:.3f}  {row['fallback_share_at_recall']:.3f}"
        )
    return "\n".join(lines)
