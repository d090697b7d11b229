"""The Detectors section: how well each risk score ranks the decisions a collision follows.

Reads every ``<run>/detectors/<seed>/detectors.parquet`` (``crowdlens detectors``, one benchmark
per training seed) and lays out, per detector and horizon, the AUROC and AP as the mean ± std
over the training seeds with each seed's 95 % episode-bootstrap interval, and the fallback share
a threshold needs to catch 90 % of the pre-collision decisions.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from crowdlens.report.markdown import bullets, md_table

logger = logging.getLogger(__name__)

DETECTORS_PNG = "detectors_roc.png"
DETECTOR_LABELS = {
    "neg_ttc": "−time to collision (non-learned)",
    "neg_distance": "−distance to nearest human (non-learned)",
    "esm_novelty": "ensemble novelty (ESM-NE)",
}


NON_LEARNED = ("neg_ttc", "neg_distance")
"""The geometric baselines a learned detector is measured against."""


def label(detector: str) -> str:
    """A reader's name for a detector column (``ldm:sarl-ldm`` → ``LDM G (sarl-ldm)``)."""
    if detector.startswith("ldm:"):
        return f"LDM G(h, π(h)) ({detector[4:]})"
    if detector.startswith("energy:"):
        return f"flow energy E(h, π(h)) alone ({detector[7:]})"
    return DETECTOR_LABELS.get(detector, detector)


def load_benchmarks(run: Path) -> list[tuple[str, pl.DataFrame]]:
    """(benchmark directory name, its results table) for every benchmark under ``run/detectors``."""
    root = run / "detectors"
    found = []
    for path in sorted(root.glob("*/detectors.parquet")) if root.is_dir() else []:
        if path.parent.name.startswith("."):
            continue
        try:
            found.append((path.parent.name, pl.read_parquet(path)))
        except (OSError, pl.exceptions.PolarsError) as exc:
            logger.warning("unreadable %s: %s", path, exc)
    return found


def _mean_std(values: Sequence[float]) -> str:
    finite = [v for v in values if np.isfinite(v)]
    if not finite:
        return "—"
    if len(finite) == 1:
        return f"{finite[0]:.3f}"
    return f"{np.mean(finite):.3f} ± {np.std(finite, ddof=1):.3f}"


def detectors_section(run: Path, staging: Path) -> tuple[str, dict[str, Any]]:
    """The Markdown of the Detectors section and its numbers; copies the first benchmark's ROC figure."""
    benchmarks = load_benchmarks(run)
    if not benchmarks:
        return "_No detector benchmark in this run (`crowdlens detectors`): section not written._", {}
    frame = pl.concat([table.with_columns(pl.lit(name).alias("benchmark")) for name, table in benchmarks])
    rows: list[list[str]] = []
    numbers: dict[str, dict[str, dict[str, list[float]]]] = {}
    for (detector, horizon), group in frame.group_by("detector", "horizon_steps", maintain_order=True):
        per_seed = group.sort("benchmark")
        intervals = "; ".join(f"{r['auroc_lo']:.2f}–{r['auroc_hi']:.2f}" for r in per_seed.iter_rows(named=True))
        rows.append(
            [
                label(str(detector)),
                str(horizon),
                _mean_std(per_seed["auroc"].to_list()),
                intervals,
                _mean_std(per_seed["ap"].to_list()),
                f"{np.mean(per_seed['base_rate'].to_numpy()):.3f}",
                _mean_std(per_seed["fallback_share_at_recall"].to_list()),
            ]
        )
        numbers.setdefault(str(detector), {})[str(horizon)] = {
            "auroc": per_seed["auroc"].to_list(),
            "ap": per_seed["ap"].to_list(),
            "fallback_share_at_recall": per_seed["fallback_share_at_recall"].to_list(),
        }
    headers = ["detector", "H [steps]", "AUROC (mean ± std)", "AUROC 95 % CI per seed", "AP", "base rate", "fallback share at 90 % recall"]
    table = md_table(headers, rows, numeric=[False, True, True, False, True, True, True])
    ranked = []
    for horizon in sorted(frame["horizon_steps"].unique().to_list()):
        mean_auroc = (
            frame.filter(pl.col("horizon_steps") == horizon).group_by("detector").agg(pl.col("auroc").mean()).sort("auroc", descending=True)
        )
        best = mean_auroc.row(0, named=True)
        ranked.append(f"H = {horizon} steps: the best-ranking score is {label(best['detector'])} (mean AUROC {best['auroc']:.3f}).")
        learned = mean_auroc.filter(pl.col("detector").str.starts_with("ldm:"))
        baselines = mean_auroc.filter(pl.col("detector").is_in(list(NON_LEARNED)))
        if baselines.height:
            base = baselines.row(0, named=True)
            for row in learned.iter_rows(named=True):
                gap = base["auroc"] - row["auroc"]
                side = f"{gap:.3f} below" if gap >= 0 else f"{-gap:.3f} above"
                baseline = f"{label(base['detector'])} ({base['auroc']:.3f})"
                ranked.append(f"H = {horizon} steps: {label(row['detector'])} {row['auroc']:.3f}, {side} {baseline}.")
    first = run / "detectors" / benchmarks[0][0] / "roc.png"
    figure = ""
    if first.is_file():
        shutil.copyfile(first, staging / DETECTORS_PNG)
        figure = f"![ROC curves of the detectors]({DETECTORS_PNG})\n\nROC curves of the first benchmark (`{benchmarks[0][0]}`).\n\n"
    text = (
        "Vanilla Att-CQL drives calibration episodes (seeds disjoint from the dataset's and the test seeds); every decision is "
        "labelled *a collision follows within H steps* and scored by every detector for the action the policy proposes. AUROC: "
        "the probability that a decision a collision follows scores above one it does not (0.5: chance); AP: average precision "
        "(the base rate is a random score's). The fallback share is the share of all decisions a threshold flags when it "
        f"catches 90 % of the risky ones. {len(benchmarks)} benchmark(s): {', '.join(name for name, _ in benchmarks)}.\n\n"
        + figure
        + table
        + "\n\n"
        + bullets(ranked)
    )
    return text, numbers
