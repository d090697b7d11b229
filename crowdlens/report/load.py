"""Reading a run directory: every cell's summary, the manifests, ``reproduce.json``; the cells found.

:class:`Metrics` holds our numbers for one cell; published rows are matched to cells by
(method, encoder, scenario, humans, k), summary rows to cells by run_id (the cell's directory name).
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import polars as pl

from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import method_spec
from crowdlens.eval.metrics import SUMMARY_SCHEMA, scan_runs, summarize
from crowdlens.protocol.cells import LDM_VARIANTS, Cell, Key, LDMVariant

logger = logging.getLogger(__name__)


K_TOLERANCE = 1e-4
"""k and thresholds are stored as float32; keys match within this."""


Interval = tuple[float, float] | None
"""A 95 % confidence interval (low, high), or None where there is none (e.g. RT without success)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class Metrics:
    """Our numbers for one cell (one :data:`SUMMARY_SCHEMA` row), with the 95 % intervals of SR, TR, CR and RT."""

    episodes: int
    sr: float
    tr: float
    cr: float
    rt: float | None
    """s, successful episodes only; None without success."""
    ct: float | None
    """ms per decision."""
    fallback: float | None
    """Share of the decisions taken by the fallback."""
    novelty_threshold: float | None = None
    sr_ci: Interval = None
    tr_ci: Interval = None
    cr_ci: Interval = None
    rt_ci: Interval = None
    seeds: int = 1
    """Training seeds the numbers pool: rates and RT are means over the seeds' evaluations, the
    intervals those of all their episodes together."""
    spread: Mapping[str, float] = field(default_factory=dict)
    """Std over the training seeds of ``sr``, ``tr``, ``cr``, ``rt`` (empty for one seed)."""

    def interval(self, attr: str) -> Interval:
        """The interval of metric ``attr`` (``sr``, ``tr``, ``cr``, ``rt``); None for the others."""
        value: Interval = getattr(self, f"{attr}_ci", None)
        return value

    def std(self, attr: str) -> float | None:
        """The std of metric ``attr`` over the training seeds; None for one seed."""
        return self.spread.get(attr)


def finite(value: Any) -> float | None:
    return None if value is None or not math.isfinite(float(value)) else float(value)


def _interval(row: Mapping[str, Any], column: str) -> Interval:
    low, high = finite(row.get(f"{column}_lo")), finite(row.get(f"{column}_hi"))
    return None if low is None or high is None else (low, high)


SEED_SUFFIX = re.compile(r"^(?P<cell>.+)_s(?P<seed>\d+)$")
"""An evaluation directory ``<cell>_s<seed>`` holds one training seed's run of ``<cell>``."""


def first_seed_dir(eval_dir: Path, cell: str) -> Path:
    """The directory of ``cell``'s evaluation: ``<cell>`` itself, else its lowest-numbered ``<cell>_s<seed>``."""
    plain = eval_dir / cell
    if plain.is_dir() or not eval_dir.is_dir():
        return plain
    seeds = [int(m.group("seed")) for d in eval_dir.iterdir() if (m := SEED_SUFFIX.match(d.name)) and m.group("cell") == cell]
    return eval_dir / f"{cell}_s{min(seeds)}" if seeds else plain


def manifests_of(manifests: Mapping[str, Mapping[str, Any]], cell: str) -> list[Mapping[str, Any]]:
    """The manifests of ``cell``'s evaluations: its own directory's, or one per training seed, by seed."""
    if cell in manifests:
        return [manifests[cell]]
    seeded = [(int(m.group("seed")), v) for k, v in manifests.items() if (m := SEED_SUFFIX.match(k)) and m.group("cell") == cell]
    return [v for _, v in sorted(seeded, key=lambda kv: kv[0])]


def results_by_cell(summary: pl.DataFrame, per_seed: Mapping[str, pl.DataFrame] | None = None) -> dict[str, Metrics]:
    """Cell name (run_id) → its metrics, from a :func:`~crowdlens.eval.metrics.summarize` table.

    Args:
        summary: one row per cell (pooled over seeds where it has several).
        per_seed: cell name → its seeds' summary rows; their means replace the pooled rates and
            RT, and their std becomes the spread.
    """
    out: dict[str, Metrics] = {}
    for name, metrics in _rows(summary).items():
        seeds = (per_seed or {}).get(name)
        if seeds is None or seeds.height < 2:
            out[name] = metrics
            continue
        # One row per seed, all with the cell's run_id: read them as a list, not keyed by run_id.
        by_seed = [_metrics(row) for row in seeds.iter_rows(named=True)]
        means, spread = {}, {}
        for attr in ("sr", "tr", "cr", "rt"):
            values = [v for v in (getattr(m, attr) for m in by_seed) if v is not None]
            if values:
                means[attr] = sum(values) / len(values)
                spread[attr] = (sum((v - means[attr]) ** 2 for v in values) / max(len(values) - 1, 1)) ** 0.5
        out[name] = replace(metrics, seeds=len(by_seed), spread=spread, **means)
    return out


def _rows(summary: pl.DataFrame) -> dict[str, Metrics]:
    return {row["run_id"]: _metrics(row) for row in summary.iter_rows(named=True)}


def _metrics(row: Mapping[str, Any]) -> Metrics:
    return Metrics(
        episodes=int(row["episodes"]),
        sr=float(row["success_rate"]),
        tr=float(row["timeout_rate"]),
        cr=float(row["collision_rate"]),
        rt=finite(row["nav_time_s"]),
        ct=finite(row["decision_ms"]),
        fallback=finite(row["fallback_share"]),
        novelty_threshold=finite(row["novelty_threshold"]),
        sr_ci=_interval(row, "success_rate"),
        tr_ci=_interval(row, "timeout_rate"),
        cr_ci=_interval(row, "collision_rate"),
        rt_ci=_interval(row, "nav_time_s"),
    )


def same_threshold(a: float | None, b: float | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and abs(a - b) <= K_TOLERANCE)


def find_cell(cells: Sequence[Cell], key: Key) -> Cell | None:
    """The first cell with ``key`` = (method, encoder, scenario, humans, k, LDM variant, calibrated), or None."""
    for cell in cells:
        if cell.key[:4] == key[:4] and same_threshold(cell.k, key[4]) and cell.key[5:] == key[5:]:
            return cell
    return None


def quantile_of(threshold: float | None, thresholds: Mapping[float, float]) -> float | None:
    """The quantile whose absolute threshold is ``threshold``, or None."""
    if threshold is None:
        return None
    for quantile, value in thresholds.items():
        if math.isclose(value, threshold, rel_tol=1e-4, abs_tol=1e-7):
            return quantile
    return None


def infer_cells(summary: pl.DataFrame, novelty_thresholds: Mapping[float, float]) -> list[Cell]:
    """One cell per summary row; an ESM-NE cell's quantile is looked up in ``novelty_thresholds``."""
    cells = []
    for row in summary.iter_rows(named=True):
        params: dict[str, Any] = {}
        parts = str(row["run_id"]).split("_")
        calibrated = "cal" in parts
        ldm: LDMVariant | None = next((v for v in LDM_VARIANTS if v in parts), None)
        if row["method"] in ("cql-ldm", "cql-ldm-filter"):
            ldm = ldm or "default"
            if not calibrated:  # a calibrated threshold differs between the training seeds: the spec keeps its defaults
                params["k"] = finite(row["k"])
        elif row["method"] == "cql-esm-ne" and not calibrated:
            threshold = finite(row["novelty_threshold"])
            quantile = quantile_of(threshold, novelty_thresholds)
            params = {"novelty_quantile": quantile} if quantile is not None else {"novelty_threshold": threshold}
        try:
            method = method_spec(row["method"], params)
        except CrowdlensError as exc:
            logger.warning("skipping summary row %s: %s", row["run_id"], exc)
            continue
        cells.append(Cell(row["run_id"], method, row["encoder"], row["scenario"], int(row["humans"]), ldm, calibrated))
    return cells


@dataclass(frozen=True, slots=True)
class RunData:
    """What :func:`load_run` found in a run directory."""

    summary: pl.DataFrame
    """:data:`SUMMARY_SCHEMA`, one row per evaluated cell (the episodes of all its training seeds
    together), run_id = the cell's name (its directory, without a ``_s<seed>`` suffix)."""
    per_seed: dict[str, pl.DataFrame]
    """Cell name → one summary row per training seed (cells evaluated once per seed only)."""
    reproduce: dict[str, Any] | None
    reproduce_error: str | None
    manifests: dict[str, dict[str, Any]]


def _cell_dirs(eval_dir: Path) -> list[Path]:
    if not eval_dir.is_dir():
        return []
    # Dot-directories are an evaluation's staging area (renamed into place when complete).
    return sorted(d for d in eval_dir.iterdir() if d.is_dir() and not d.name.startswith(".") and (d / "episodes.parquet").is_file())


def read_ledger(path: Path) -> dict[str, Any] | None:
    """``reproduce.json`` as a dict, or None if it is not JSON or not an object (cut short, or a user's file)."""
    try:
        data = json.loads(path.read_text())
    except ValueError:  # not JSON, or not UTF-8
        return None
    return data if isinstance(data, dict) else None


def check_run_dir(run_dir: Path) -> None:
    """Refuse a directory that is no run of ``reproduce`` or ``quickstart``: it holds neither an evaluated
    cell under ``eval/`` nor a ``reproduce.json``, so its report would be empty (a mistyped path, or the
    ``eval`` directory itself).

    Raises:
        CrowdlensError: with what the directory lacks and what to pass instead.
    """
    if not run_dir.is_dir():
        raise CrowdlensError(f"{run_dir} is not a run directory")
    if _cell_dirs(run_dir / "eval"):
        return
    ledger = run_dir / "reproduce.json"
    if ledger.is_file():
        if read_ledger(ledger) is not None:
            return
        raise CrowdlensError(
            f"{run_dir} holds no evaluated cell, and its reproduce.json is not a crowdlens run ledger; "
            "pass the --out of `crowdlens reproduce` or `crowdlens quickstart`"
        )
    if _cell_dirs(run_dir):
        advice = f"it holds evaluated cells itself: pass its parent, {run_dir.resolve().parent}"
    else:
        advice = "pass the --out of `crowdlens reproduce` or `crowdlens quickstart`"
    raise CrowdlensError(f"{run_dir} is not a run directory (no eval/<cell>/episodes.parquet, no reproduce.json); {advice}")


def load_run(run_dir: str | Path) -> RunData:
    """Read the summary of every cell under ``run_dir/eval``, reproduce.json and the cells' manifests."""
    run = Path(run_dir)
    groups: dict[str, list[pl.LazyFrame]] = {}
    seed_rows: dict[str, list[pl.DataFrame]] = {}
    manifests: dict[str, dict[str, Any]] = {}
    for cell_dir in _cell_dirs(run / "eval"):
        match = SEED_SUFFIX.match(cell_dir.name)
        cell = match.group("cell") if match else cell_dir.name
        try:
            # The directory name identifies the cell (and seed), whatever run_id the file carries.
            episodes = scan_runs(cell_dir / "episodes.parquet").with_columns(run_id=pl.lit(cell))
            if match:
                seed_rows.setdefault(cell, []).append(summarize(episodes))
            groups.setdefault(cell, []).append(episodes)
        except (OSError, pl.exceptions.PolarsError, CrowdlensError) as exc:
            logger.warning("skipping %s: %s", cell_dir, exc)
            continue
        manifest_path = cell_dir / "manifest.json"
        if manifest_path.is_file():
            try:
                manifests[cell_dir.name] = dict(json.loads(manifest_path.read_text()))
            except (OSError, ValueError) as exc:
                logger.warning("unreadable %s: %s", manifest_path, exc)
    # Pooled over seeds, a cell's per-seed thresholds (each seed's δ and novelty threshold) are
    # not one configuration: they are dropped from the pooled row (the per-seed rows keep them).
    pooled = pl.lit(None, dtype=pl.Float32)
    frames = [
        summarize(pl.concat(parts).with_columns(delta_nats=pooled, novelty_threshold=pooled) if len(parts) > 1 else parts[0])
        for parts in groups.values()
    ]
    summary = pl.concat(frames) if frames else SUMMARY_SCHEMA.to_frame()
    summary = summary.filter(pl.col("episodes") > 0)
    per_seed = {cell: pl.concat(rows) for cell, rows in seed_rows.items()}
    reproduce: dict[str, Any] | None = None
    error: str | None = None
    path = run / "reproduce.json"
    if path.is_file():
        try:
            reproduce = read_ledger(path)
        except OSError as exc:
            error = f"unreadable: {exc}"
        else:
            error = None if reproduce is not None else "not a crowdlens run ledger"
    else:
        error = "missing"
    return RunData(summary=summary, per_seed=per_seed, reproduce=reproduce, reproduce_error=error, manifests=manifests)


def read_optional(path: Path) -> pl.DataFrame | None:
    if not path.is_file():
        return None
    try:
        return pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as exc:
        logger.warning("unreadable %s: %s", path, exc)
        return None


def novelty_thresholds_of(reproduce: Mapping[str, Any] | None) -> dict[float, float]:
    """reproduce.json's quantile → absolute ESM-NE threshold map (empty when absent or malformed)."""
    raw = reproduce.get("novelty_thresholds") if reproduce else None
    if not isinstance(raw, Mapping):
        return {}
    out = {}
    for q, v in raw.items():
        try:
            out[float(q)] = float(v)
        except (TypeError, ValueError):
            logger.warning("ignoring novelty threshold %r: %r", q, v)
    return out
