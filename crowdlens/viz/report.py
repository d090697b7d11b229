"""The reproduction report: the paper's Tables I–III and Figs. 3–5, ours beside the published numbers.

:func:`build_report` reads a ``crowdlens reproduce`` run directory::

    <run>/reproduce.json                      commands, configs, version, dataset and model hashes, stage times
    <run>/eval/<cell>/episodes.parquet        one directory per evaluated cell (+ summary, manifest.json, ...)
    <run>/eval/<cell>/{latents,trajectories}.parquet    Table III material (recorded episodes)
    <run>/models/sarl/train_latents.parquet   a sample of the training latents under the SARL policy

and writes ``<out>/README.md`` (Markdown), the figures as PNG and ``numbers.json`` (the
headline numbers the prose is generated from), all into a temporary sibling directory that
is renamed into place at the end. Anything may be missing: a cell that was not run shows as
"— (not run)", a figure without data is replaced by a sentence saying so.

Which cells to expect comes from the caller (``crowdlens.experiments.protocol.paper_cells()``;
this layer may not import the experiments layer). Without it, the report lays out the cells it
finds, and still marks every published row that has no matching run. Published rows are matched
to cells by (method, encoder, scenario, humans, k), summary rows to cells by run_id (the cell's
directory name).

The tables and the prose are pure functions of :class:`Metrics` values; only :func:`load_run`,
the figure writers and :func:`build_report` touch files. No timestamps enter the output, so the
same run directory gives the same report, byte for byte.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from matplotlib.figure import Figure
from numpy.typing import NDArray

from crowdlens import __version__
from crowdlens.eval.cells import Cell
from crowdlens.eval.metrics import SUMMARY_SCHEMA, scan_runs, summarize
from crowdlens.provenance import CrowdlensError
from crowdlens.viz import paper, plots
from crowdlens.viz.tsne import tsne

logger = logging.getLogger(__name__)

DASH = "—"
NOT_RUN = "— (not run)"
REAL_TIME_MS = 10.0
"""§V-C1: every variant computed a decision in under 10 ms, "capable of running in real-time"."""
K_TOLERANCE = 1e-4
"""k and thresholds are stored as float32; keys match within this."""

FIG3_PNG = "fig3_settings.png"
FIG4_PNG = "fig4_tradeoff.png"
FIG5_PNG = "fig5_tradeoff.png"
TABLE3_TRAJ_PNG = "table3_trajectories.png"
TABLE3_TSNE_PNG = "table3_latents.png"


# --- cells and their results ---------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class Metrics:
    """Our numbers for one cell (one :data:`SUMMARY_SCHEMA` row)."""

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


def _finite(value: Any) -> float | None:
    return None if value is None or not math.isfinite(float(value)) else float(value)


def results_by_cell(summary: pl.DataFrame) -> dict[str, Metrics]:
    """Cell name (run_id) → its metrics, from a :func:`~crowdlens.eval.metrics.summarize` table."""
    out: dict[str, Metrics] = {}
    for row in summary.iter_rows(named=True):
        out[row["run_id"]] = Metrics(
            episodes=int(row["episodes"]),
            sr=float(row["success_rate"]),
            tr=float(row["timeout_rate"]),
            cr=float(row["collision_rate"]),
            rt=_finite(row["nav_time"]),
            ct=_finite(row["decision_ms"]),
            fallback=_finite(row["fallback_share"]),
            novelty_threshold=_finite(row["novelty_threshold"]),
        )
    return out


def _same(a: float | None, b: float | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and abs(a - b) <= K_TOLERANCE)


def find_cell(cells: Sequence[Cell], key: paper.Key) -> Cell | None:
    """The first cell with ``key`` = (method, encoder, scenario, humans, k), or None."""
    method, encoder, scenario, humans, k = key
    for cell in cells:
        if (cell.method, cell.encoder, cell.scenario, cell.humans) == (method, encoder, scenario, humans) and _same(cell.k, k):
            return cell
    return None


def _quantile_of(threshold: float | None, thresholds: Mapping[float, float]) -> float | None:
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
        cells.append(
            Cell(
                name=row["run_id"],
                method=row["method"],
                encoder=row["encoder"],
                scenario=row["scenario"],
                humans=int(row["humans"]),
                k=_finite(row["k"]),
                novelty_quantile=_quantile_of(_finite(row["novelty_threshold"]), novelty_thresholds),
            )
        )
    return cells


# --- formatting ----------------------------------------------------------------------------------


def _num(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:.{digits}f}"


def _signed(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:+.{digits}f}"


def _pct(value: float | None, digits: int = 1) -> str:
    return DASH if value is None else f"{100 * value:.{digits}f} %"


def md_table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, numeric: Sequence[bool] | None = None) -> str:
    """A GitHub-flavoured Markdown table; ``numeric`` columns are right-aligned."""
    numeric = numeric if numeric is not None else [False] * len(headers)
    lines = ["| " + " | ".join(headers) + " |", "| " + " | ".join("---:" if n else "---" for n in numeric) + " |"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _bullets(lines: Sequence[str]) -> str:
    return "\n".join(f"- {line}" for line in lines)


# --- Tables I and II -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Compared:
    """A published row with our result for the same configuration."""

    paper: paper.PaperRow
    cell: str | None
    """Name of the protocol cell with the row's key; None when the protocol has none."""
    ours: Metrics | None
    """None when the cell was not run."""


def compare(rows: Sequence[paper.PaperRow], cells: Sequence[Cell], results: Mapping[str, Metrics]) -> list[Compared]:
    out = []
    for row in rows:
        cell = find_cell(cells, row.key)
        out.append(Compared(row, cell.name if cell else None, results.get(cell.name) if cell else None))
    return out


TABLE_METRICS: tuple[tuple[str, str, int, int], ...] = (
    # (header, attribute, our digits, the paper's digits)
    ("SR ↑", "sr", 3, 2),
    ("TR ↓", "tr", 3, 2),
    ("CR ↓", "cr", 3, 2),
    ("RT [s] ↓", "rt", 2, 2),
    ("CT [ms] ↓", "ct", 2, 1),
)


def _ours(compared: Compared, attr: str) -> float | None:
    return None if compared.ours is None else getattr(compared.ours, attr)


def comparison_table(rows: Sequence[Compared]) -> str:
    """Cells read "ours / paper (ours − paper)"; rows not run read "— / paper"."""
    headers = ["method"] + [f"{h} ours / paper (Δ)" for h, *_ in TABLE_METRICS] + ["fallback share (ours)", "episodes"]
    body = []
    for row in rows:
        cells = [row.paper.label]
        for _, attr, ours_digits, paper_digits in TABLE_METRICS:
            ours, published = _ours(row, attr), getattr(row.paper, attr)
            text = f"{_num(ours, ours_digits)} / {published:.{paper_digits}f}"
            if ours is not None:
                text += f" ({_signed(ours - published, ours_digits)})"
            cells.append(text)
        cells.append(DASH if row.ours is None else _pct(row.ours.fallback))
        cells.append(NOT_RUN if row.ours is None else str(row.ours.episodes))
        body.append(cells)
    return md_table(headers, body, numeric=[False] + [True] * (len(headers) - 1))


def cr_reduction(before: float | None, after: float | None) -> float | None:
    """Relative collision-rate reduction (before − after) / before; None when undefined."""
    if before is None or after is None or before <= 0:
        return None
    return (before - after) / before


def metric_gaps(rows: Sequence[Compared]) -> list[str]:
    """Per metric: the range of ours − paper over the rows run, and the largest gap."""
    lines = []
    for header, attr, digits, _ in TABLE_METRICS:
        gaps = [(row.paper.label, _ours(row, attr), getattr(row.paper, attr)) for row in rows]
        gaps = [(label, ours - published, published) for label, ours, published in gaps if ours is not None]
        if not gaps:
            continue
        name = header.split(" ")[0]
        largest = max(gaps, key=lambda g: abs(g[1]))
        relative = f" ({_signed(100 * largest[1] / largest[2], 0)} %)" if largest[2] and attr in ("rt", "ct") else ""
        mean_abs = sum(abs(g[1]) for g in gaps) / len(gaps)
        lines.append(
            f"{name}: ours − paper ranges over [{_signed(min(g[1] for g in gaps), digits)}, "
            f"{_signed(max(g[1] for g in gaps), digits)}] across {len(gaps)} row(s), mean |Δ| {mean_abs:.{digits}f}; "
            f"largest for {largest[0]}: {_signed(largest[1], digits)}{relative}."
        )
    return lines


def order_agreement(rows: Sequence[Compared], attr: str) -> tuple[int, int] | None:
    """(pairs ordered like the paper, pairs the paper orders strictly) over the rows run; None if < 2."""
    run = [(getattr(r.paper, attr), _ours(r, attr)) for r in rows if _ours(r, attr) is not None]
    pairs = agree = 0
    for i in range(len(run)):
        for j in range(i + 1, len(run)):
            (pi, oi), (pj, oj) = run[i], run[j]
            if pi == pj:
                continue
            pairs += 1
            agree += int((pi - pj) * (oi - oj) > 0)  # type: ignore[operator]
    return None if pairs == 0 else (agree, pairs)


def _by_method(rows: Sequence[Compared]) -> dict[tuple[str, float | None], Compared]:
    return {(r.paper.key[0], r.paper.key[4]): r for r in rows}


def _reduction_line(name: str, before: Compared, after: Compared) -> str:
    published = cr_reduction(before.paper.cr, after.paper.cr)
    paper_text = f"paper {before.paper.cr:.2f} → {after.paper.cr:.2f} ({_pct(published)} fewer collisions)"
    if before.ours is None or after.ours is None:
        missing = [r.paper.label for r in (before, after) if r.ours is None]
        return f"{name}: not computable ({', '.join(missing)} not run); {paper_text}."
    ours = cr_reduction(before.ours.cr, after.ours.cr)
    if ours is None:
        return f"{name}: ours {before.ours.cr:.3f} → {after.ours.cr:.3f}, reduction undefined (no collision without LDM); {paper_text}."
    gap = f"{100 * (ours - published):+.1f} percentage points vs the paper" if published is not None else ""
    return (
        f"{name}: ours {before.ours.cr:.3f} → {after.ours.cr:.3f} ({_pct(ours)} fewer collisions); "
        f"{paper_text}; {gap}."
    )


def _faster_line(name: str, a: Compared, b: Compared) -> str:
    """Whether ``a`` navigates faster (lower RT) than ``b``, ours and the paper's."""
    published = b.paper.rt - a.paper.rt
    paper_text = f"paper: {a.paper.rt:.2f} s vs {b.paper.rt:.2f} s, {'faster' if published > 0 else 'slower'} by {abs(published):.2f} s"
    ours_a, ours_b = _ours(a, "rt"), _ours(b, "rt")
    if ours_a is None or ours_b is None:
        why = "not run" if a.ours is None or b.ours is None else "no successful episode"
        return f"{name}: not computable ({why}); {paper_text}."
    diff = ours_b - ours_a
    verdict = "faster" if diff > 0 else "slower" if diff < 0 else "as fast"
    agrees = "as in the paper" if (diff > 0) == (published > 0) else "unlike the paper"
    return f"{name}: ours {ours_a:.2f} s vs {ours_b:.2f} s, {a.paper.label} is {verdict} by {abs(diff):.2f} s ({agrees}); {paper_text}."


def table1_findings(rows: Sequence[Compared]) -> list[str]:
    """The Table I comparison in sentences, computed from ``rows`` (:data:`paper.TABLE_I` order)."""
    by = _by_method(rows)
    cql, esm, ldm, force = by[("cql", None)], by[("cql-esm", None)], by[("cql-ldm", -0.5)], by[("force", None)]
    lines = [
        _reduction_line("Collision rate Att-CQL → Att-CQL-LDM", cql, ldm)
        + f" (The paper's text says {100 * paper.TABLE_I_CR_REDUCTION_TEXT:.1f} %.)",
        _faster_line("RT, Att-CQL-LDM vs Force-based", ldm, force),
        _faster_line("RT, Att-CQL vs Att-CQL-LDM (the fallback costs time)", cql, ldm),
    ]
    for attr, name in (("sr", "SR"), ("cr", "CR")):
        agreement = order_agreement(rows, attr)
        if agreement is not None:
            lines.append(f"{name} ordering of the methods: {agreement[0]} of {agreement[1]} pairs ordered as in the paper.")
    cts = [(r.paper.label, r.ours.ct) for r in rows if r.ours is not None and r.ours.ct is not None]
    if cts:
        slow = [f"{label} ({ct:.2f} ms)" for label, ct in cts if ct >= REAL_TIME_MS]
        worst = max(cts, key=lambda c: c[1])
        lines.append(
            f"CT: all {len(cts)} run(s) below {REAL_TIME_MS:g} ms (slowest {worst[0]}, {worst[1]:.2f} ms), real-time as in the paper."
            if not slow
            else f"CT: {', '.join(slow)} at or above {REAL_TIME_MS:g} ms, unlike the paper (all below)."
        )
    if esm.ours is not None and cql.ours is not None and esm.ours.ct is not None and cql.ours.ct is not None:
        lines.append(
            f"CT of the ensemble vs one policy: ours {esm.ours.ct / cql.ours.ct:.1f}×, paper {esm.paper.ct / cql.paper.ct:.1f}×."
        )
    if ldm.ours is not None and ldm.ours.fallback is not None:
        lines.append(f"Att-CQL-LDM handed {_pct(ldm.ours.fallback)} of its decisions to the force-based fallback.")
    return lines + metric_gaps(rows)


def table2_findings(rows: Sequence[Compared], att_cql: Compared, force: Compared) -> list[str]:
    """The Table II comparison: the LDM's effect with the GCN encoder, GCN vs attention, LDM vs Force."""
    by = _by_method(rows)
    cql = by[("cql", None)]
    lines = [_reduction_line(f"Collision rate GCN-CQL → {r.paper.label}", cql, r) for r in rows if r is not cql]
    # The paper: GCN is the more aggressive encoder (faster, more collisions) than attention.
    if cql.ours is not None and att_cql.ours is not None and cql.ours.rt is not None and att_cql.ours.rt is not None:
        faster = cql.ours.rt < att_cql.ours.rt
        riskier = cql.ours.cr > att_cql.ours.cr
        lines.append(
            f"GCN-CQL vs Att-CQL: ours RT {cql.ours.rt:.2f} vs {att_cql.ours.rt:.2f} s, CR {cql.ours.cr:.3f} vs "
            f"{att_cql.ours.cr:.3f}; GCN is {'faster' if faster else 'not faster'} and {'riskier' if riskier else 'not riskier'} "
            f"(paper: faster and riskier, RT {cql.paper.rt:.2f} vs {att_cql.paper.rt:.2f} s, CR {cql.paper.cr:.2f} vs {att_cql.paper.cr:.2f})."
        )
    else:
        lines.append("GCN-CQL vs Att-CQL: not computable (a cell not run or without success).")
    for row in rows:
        if row is not cql:
            lines.append(_faster_line(f"RT, {row.paper.label} vs Force-based", row, force))
    return lines + metric_gaps(rows)


# --- Fig. 3 --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SettingResult:
    scenario: str
    humans: int
    label: str
    cell: str | None
    ours: Metrics | None


def fig3_results(cells: Sequence[Cell], results: Mapping[str, Metrics]) -> list[SettingResult]:
    """The 9 settings × 3 methods of Fig. 3, scenario-major."""
    out = []
    for scenario, _ in paper.FIG3_SCENARIOS:
        for humans in paper.FIG3_HUMANS:
            for label, method, encoder, k in paper.FIG3_METHODS:
                cell = find_cell(cells, (method, encoder, scenario, humans, k))
                out.append(SettingResult(scenario, humans, label, cell.name if cell else None, results.get(cell.name) if cell else None))
    return out


def fig3_table(settings: Sequence[SettingResult]) -> str:
    rows = []
    for s in settings:
        m = s.ours
        rows.append(
            [s.scenario, str(s.humans), s.label]
            + ([DASH] * 5 + [NOT_RUN] if m is None else [f"{m.sr:.3f}", f"{m.tr:.3f}", f"{m.cr:.3f}", _num(m.rt, 2), _pct(m.fallback), str(m.episodes)])
        )
    headers = ["scenario", "humans", "method", "SR", "TR", "CR", "RT [s]", "fallback share", "episodes"]
    return md_table(headers, rows, numeric=[False, True, False] + [True] * 6)


def _setting(settings: Sequence[SettingResult], scenario: str, humans: int, label: str) -> Metrics | None:
    for s in settings:
        if (s.scenario, s.humans, s.label) == (scenario, humans, label):
            return s.ours
    return None


def fig3_speedups(settings: Sequence[SettingResult]) -> list[tuple[paper.SpeedupClaim, float | None]]:
    """Per stated speed-up: our RT(Force) − RT(Att-CQL-LDM) in the same setting, or None."""
    out = []
    for claim in paper.FIG3_SPEEDUPS:
        ldm = _setting(settings, claim.scenario, claim.humans, "Att-CQL-LDM")
        force = _setting(settings, claim.scenario, claim.humans, "Force")
        ours = None if ldm is None or force is None or ldm.rt is None or force.rt is None else force.rt - ldm.rt
        out.append((claim, ours))
    return out


def fig3_findings(settings: Sequence[SettingResult]) -> list[str]:
    lines = []
    for claim, ours in fig3_speedups(settings):
        where = f"{claim.humans}-human {claim.scenario}"
        if ours is None:
            lines.append(f"Att-CQL-LDM vs Force RT in {where}: not computable; paper: LDM {claim.seconds:.2f} s quicker.")
        else:
            lines.append(
                f"Att-CQL-LDM vs Force RT in {where}: ours LDM {abs(ours):.2f} s {'quicker' if ours > 0 else 'slower'} "
                f"(paper: {claim.seconds:.2f} s quicker; difference {ours - claim.seconds:+.2f} s)."
            )
    pairs = []
    for scenario, _ in paper.FIG3_SCENARIOS:
        for humans in paper.FIG3_HUMANS:
            pairs.append((scenario, humans, *(_setting(settings, scenario, humans, label) for label, *_ in paper.FIG3_METHODS)))
    both = [(s, h, c, l_) for s, h, c, l_, _ in pairs if c is not None and l_ is not None]
    if both:
        fewer = [f"{h}-human {s}" for s, h, c, l_ in both if l_.cr < c.cr]
        others = [f"{h}-human {s}" for s, h, c, l_ in both if not l_.cr < c.cr]
        lines.append(
            f"Att-CQL-LDM collides less than Att-CQL in {len(fewer)} of {len(both)} settings run (paper: all 9)"
            + (f"; not in: {', '.join(others)}." if others else ".")
        )
    quick = [(s, h, l_, f) for s, h, _, l_, f in pairs if l_ is not None and f is not None and l_.rt is not None and f.rt is not None]
    if quick:
        slower = [f"{h}-human {s}" for s, h, l_, f in quick if not l_.rt < f.rt]  # type: ignore[operator]
        lines.append(
            f"Att-CQL-LDM is quicker than Force in {len(quick) - len(slower)} of {len(quick)} settings with both RTs "
            f"(paper: all settings)" + (f"; not in: {', '.join(slower)}." if slower else ".")
        )
    gaps = [(abs(l_.cr - f.cr), s, h) for s, h, _, l_, f in pairs if l_ is not None and f is not None]
    if gaps:
        gap, s, h = max(gaps)
        lines.append(f"Largest |CR(Att-CQL-LDM) − CR(Force)|: {gap:.3f} in {h}-human {s} (paper: the two are almost always equal).")
    timeouts = {}
    for scenario, _ in paper.FIG3_SCENARIOS:
        values = [s.ours.tr for s in settings if s.scenario == scenario and s.ours is not None]
        if values:
            timeouts[scenario] = sum(values) / len(values)
    if timeouts:
        lines.append(
            "Mean timeout rate per scenario (all methods and crowd sizes run): "
            + ", ".join(f"{k} {v:.3f}" for k, v in timeouts.items())
            + " (paper: static humans cause many timeouts)."
        )
    return lines


def fig3_panels(settings: Sequence[SettingResult]) -> list[plots.OutcomePanel]:
    short = {"Att-CQL": "CQL", "Att-CQL-LDM": "CQL-LDM", "Force": "Force"}
    titles = {"circle": "circle crossing", "street": "street crossing", "static": "static humans"}
    panels = []
    for scenario, _ in paper.FIG3_SCENARIOS:
        for humans in paper.FIG3_HUMANS:
            bars = []
            for s in settings:
                if (s.scenario, s.humans) == (scenario, humans):
                    m = s.ours
                    bars.append(
                        plots.OutcomeBar(
                            label=short.get(s.label, s.label),
                            success=None if m is None else m.sr,
                            timeout=None if m is None else m.tr,
                            collision=None if m is None else m.cr,
                            nav_time=None if m is None else m.rt,
                        )
                    )
            panels.append(plots.OutcomePanel(title=f"{titles.get(scenario, scenario)}, {humans} humans", bars=tuple(bars)))
    return panels


# --- Figs. 4–5 -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SweepPoint:
    """One threshold of a detector's sweep."""

    detector: str
    """``ldm`` or ``esm`` (the ensemble novelty estimator, ESM-NE)."""
    label: str
    order: float
    """k, or the novelty quantile (threshold if no quantile): the sweep order."""
    cell: str
    ours: Metrics | None


@dataclass(frozen=True, slots=True)
class Tradeoff:
    humans: int
    ldm: tuple[SweepPoint, ...]
    esm: tuple[SweepPoint, ...]
    force: Metrics | None
    cql: Metrics | None
    published: tuple[paper.PaperPoint, ...] = field(default=())


def _esm_label(quantile: float | None, threshold: float | None) -> str:
    parts = []
    if quantile is not None:
        parts.append(f"q{quantile:.2f}")
    if threshold is not None:
        parts.append(f"{threshold:.3g}")
    return " / ".join(parts) if parts else "?"


def tradeoff(
    cells: Sequence[Cell], results: Mapping[str, Metrics], humans: int, novelty_thresholds: Mapping[float, float]
) -> Tradeoff:
    """The LDM and ESM-NE sweeps at ``humans`` (circle crossing, attention encoder) with Force and CQL."""
    ldm, esm = [], []
    for cell in cells:
        if (cell.encoder, cell.scenario, cell.humans) != ("sarl", "circle", humans):
            continue
        ours = results.get(cell.name)
        if cell.method == "cql-ldm" and cell.k is not None:
            ldm.append(SweepPoint("ldm", f"k={cell.k:+.1f}", cell.k, cell.name, ours))
        elif cell.method == "cql-esm-ne":
            q = cell.novelty_quantile
            threshold = ours.novelty_threshold if ours is not None and ours.novelty_threshold is not None else None
            if threshold is None and q is not None:
                threshold = next((v for key, v in novelty_thresholds.items() if _same(key, q)), None)
            order = q if q is not None else (threshold if threshold is not None else math.inf)
            esm.append(SweepPoint("esm", _esm_label(q, threshold), order, cell.name, ours))
    force = find_cell(cells, ("force", None, "circle", humans, None))
    cql = find_cell(cells, ("cql", "sarl", "circle", humans, None))
    return Tradeoff(
        humans=humans,
        ldm=tuple(sorted(ldm, key=lambda p: p.order)),
        esm=tuple(sorted(esm, key=lambda p: p.order)),
        force=results.get(force.name) if force else None,
        cql=results.get(cql.name) if cql else None,
        published=tuple(p for p in paper.TRADEOFF_POINTS if p.humans == humans),
    )


def _plottable(points: Sequence[SweepPoint]) -> list[SweepPoint]:
    return [p for p in points if p.ours is not None and p.ours.rt is not None]


def best_rt_below(points: Sequence[SweepPoint], cr_level: float) -> SweepPoint | None:
    """The point with the lowest RT among those with CR < ``cr_level`` (first in sweep order on ties)."""
    below = [p for p in _plottable(points) if p.ours.cr < cr_level]  # type: ignore[union-attr]
    return min(below, key=lambda p: p.ours.rt) if below else None  # type: ignore[union-attr]


def best_rt_at_or_above(points: Sequence[SweepPoint], cr_level: float) -> SweepPoint | None:
    above = [p for p in _plottable(points) if p.ours.cr >= cr_level]  # type: ignore[union-attr]
    return min(above, key=lambda p: p.ours.rt) if above else None  # type: ignore[union-attr]


def lowest_cr(points: Sequence[SweepPoint]) -> SweepPoint | None:
    """The point with the lowest CR (the lowest RT among equals)."""
    run = _plottable(points)
    return min(run, key=lambda p: (p.ours.cr, p.ours.rt)) if run else None  # type: ignore[union-attr]


def _point_text(point: SweepPoint | None) -> str:
    if point is None or point.ours is None:
        return "none"
    return f"{point.ours.rt:.2f} s at CR {point.ours.cr:.3f} ({point.label})"


def compare_best(ldm: SweepPoint | None, esm: SweepPoint | None) -> str:
    """Which detector reaches a region faster: ``ldm``, ``esm``, ``tie``, ``ldm only``, ``esm only`` or ``neither``."""
    if ldm is None and esm is None:
        return "neither"
    if esm is None:
        return "ldm only"
    if ldm is None:
        return "esm only"
    assert ldm.ours is not None and esm.ours is not None and ldm.ours.rt is not None and esm.ours.rt is not None
    return "tie" if ldm.ours.rt == esm.ours.rt else "ldm" if ldm.ours.rt < esm.ours.rt else "esm"


_VERDICT = {
    "ldm": "the LDM detector is faster: agrees with the paper",
    "ldm only": "only the LDM detector gets there: agrees with the paper",
    "esm": "the ensemble is faster: contradicts the paper",
    "esm only": "only the ensemble gets there: contradicts the paper",
    "tie": "equally fast: neither confirms nor contradicts",
    "neither": "neither detector gets there: the claim cannot be tested",
}


def tradeoff_findings(t: Tradeoff, cr_level: float = paper.TRADEOFF_CR_LEVEL) -> list[str]:
    level = f"{100 * cr_level:g} %"
    ldm_best, esm_best = best_rt_below(t.ldm, cr_level), best_rt_below(t.esm, cr_level)
    lines = [
        f"Paper ({t.humans} humans): {paper.TRADEOFF_CLAIMS[t.humans]}.",
        f"Best RT at CR < {level}: LDM {_point_text(ldm_best)}; ensemble {_point_text(esm_best)} — "
        f"{_VERDICT[compare_best(ldm_best, esm_best)]}.",
    ]
    if t.humans == 4:
        ldm_hi, esm_hi = best_rt_at_or_above(t.ldm, cr_level), best_rt_at_or_above(t.esm, cr_level)
        verdict = compare_best(ldm_hi, esm_hi)
        text = {"esm": "the ensemble is faster: agrees with the paper", "esm only": "only the ensemble has such points",
                "ldm": "the LDM detector is faster: unlike the paper", "ldm only": "only the LDM detector has such points",
                "tie": "equally fast", "neither": "no point of either detector"}[verdict]  # fmt: skip
        lines.append(f"Best RT at CR ≥ {level}: LDM {_point_text(ldm_hi)}; ensemble {_point_text(esm_hi)} — {text}.")
    lines.append(f"Lowest CR reached: LDM {_point_text(lowest_cr(t.ldm))}; ensemble {_point_text(lowest_cr(t.esm))}.")
    ran = sum(p.ours is not None for p in t.ldm + t.esm)
    lines.append(f"{ran} of {len(t.ldm) + len(t.esm)} sweep cells run; points without a successful episode have no RT and are not drawn.")
    for p in t.published:
        if p.label.startswith("Force"):
            ours = t.force
            ours_text = DASH if ours is None else f"CR {ours.cr:.3f}, RT {_num(ours.rt, 2)} s"
            lines.append(f"Force-based at {t.humans} humans: ours {ours_text}; paper CR {p.cr:.2f}, RT {p.rt:.2f} s.")
    return lines


def tradeoff_table(t: Tradeoff) -> str:
    rows = []
    for name, points in (("LDM (δ = m + kσ)", t.ldm), ("ESM-NE (quantile / threshold)", t.esm)):
        for p in points:
            m = p.ours
            rows.append(
                [name, p.label]
                + ([DASH] * 4 + [NOT_RUN] if m is None else [f"{m.sr:.3f}", f"{m.cr:.3f}", _num(m.rt, 2), _pct(m.fallback), str(m.episodes)])
            )
    for name, m in (("Force-based", t.force), ("Att-CQL (no detector)", t.cql)):
        rows.append([name, DASH] + ([DASH] * 4 + [NOT_RUN] if m is None else [f"{m.sr:.3f}", f"{m.cr:.3f}", _num(m.rt, 2), _pct(m.fallback), str(m.episodes)]))
    for p in t.published:
        rows.append([p.label, DASH, DASH, f"{p.cr:.2f}", f"{p.rt:.2f}", DASH, "paper"])
    headers = ["detector", "threshold", "SR", "CR", "RT [s]", "fallback share", "episodes"]
    return md_table(headers, rows, numeric=[False, False, True, True, True, True, True])


def tradeoff_panel(t: Tradeoff) -> plots.TradeoffPanel:
    def curve(name: str, color: str, points: Sequence[SweepPoint]) -> plots.Curve:
        run = _plottable(points)
        return plots.Curve(name=name, color=color, points=tuple(plots.CurvePoint(label=p.label, cr=p.ours.cr, rt=p.ours.rt) for p in run))  # type: ignore[union-attr,arg-type]

    markers = []
    if t.force is not None and t.force.rt is not None:
        markers.append(plots.Marker(name="Force (ours)", cr=t.force.cr, rt=t.force.rt, color="black", marker="s"))
    if t.cql is not None and t.cql.rt is not None:
        markers.append(plots.Marker(name="Att-CQL (ours)", cr=t.cql.cr, rt=t.cql.rt, color="#d62728", marker="X"))
    for p in t.published:
        color, marker = ("black", "s") if p.label.startswith("Force") else ("#d62728", "X")
        markers.append(plots.Marker(name=p.label, cr=p.cr, rt=p.rt, color=color, marker=marker, hollow=True))
    return plots.TradeoffPanel(
        title=f"circle crossing, {t.humans} humans",
        curves=(curve("LDM detector", plots.DETECTOR_COLORS["ldm"], t.ldm), curve("ensemble novelty (ESM-NE)", plots.DETECTOR_COLORS["esm"], t.esm)),
        markers=tuple(markers),
        cr_level=paper.TRADEOFF_CR_LEVEL,
    )


def _has_data(t: Tradeoff) -> bool:
    ours = [t.force, t.cql] + [p.ours for p in t.ldm + t.esm]
    return any(m is not None and m.rt is not None for m in ours)


# --- Table III -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Table3Choice:
    seed: int
    ldm_outcome: str | None
    candidates: int
    """Collided Att-CQL episodes with data in both cells."""


def pick_table3_seed(
    cql_outcomes: Mapping[int, str], ldm_outcomes: Mapping[int, str], available: set[int]
) -> Table3Choice | None:
    """The smallest seed where Att-CQL collides, preferring one where Att-CQL-LDM succeeds.

    Args:
        cql_outcomes: episode seed → outcome of vanilla Att-CQL.
        ldm_outcomes: episode seed → outcome of Att-CQL-LDM (may be partial).
        available: seeds with recorded material (trajectories or latents) in both cells.
    """
    candidates = sorted(s for s, outcome in cql_outcomes.items() if outcome == "collision" and s in available)
    if not candidates:
        return None
    seed = min(candidates, key=lambda s: (ldm_outcomes.get(s) != "success", s))
    return Table3Choice(seed=seed, ldm_outcome=ldm_outcomes.get(seed), candidates=len(candidates))


def _latent_array(series: pl.Series) -> NDArray[np.float64]:
    if isinstance(series.dtype, pl.Array):
        return np.asarray(series.to_numpy(), dtype=np.float64).reshape(series.len(), -1)
    values = series.to_list()
    return np.asarray(values, dtype=np.float64).reshape(len(values), -1)


def episode_latents(latents: pl.DataFrame | None, seed: int) -> NDArray[np.float64] | None:
    """(T, D) latents of one episode in step order, or None."""
    if latents is None:
        return None
    rows = latents.filter(pl.col("episode_seed") == seed).sort("step")
    return _latent_array(rows["latent"]) if rows.height else None


def episode_paths(trajectories: pl.DataFrame | None, seed: int) -> tuple[plots.AgentPath, NDArray[np.bool_], list[plots.AgentPath]] | None:
    """Robot path, its fallback flags and the humans' paths of one episode, or None.

    Goals: ``goal_x`` / ``goal_y`` columns when present; otherwise each human's last position
    (the robot's goal is set by the caller).
    """
    if trajectories is None:
        return None
    rows = trajectories.filter(pl.col("episode_seed") == seed).sort("agent", "step")
    if rows.height == 0:
        return None
    has_goal = "goal_x" in rows.columns and "goal_y" in rows.columns
    robot: plots.AgentPath | None = None
    fallback = np.zeros(0, dtype=bool)
    humans = []
    for (agent,), group in rows.group_by("agent", maintain_order=True):
        xy = group.select("x", "y").to_numpy().astype(np.float64)
        goal = group.select("goal_x", "goal_y").row(0) if has_goal else None
        path = plots.AgentPath(xy=xy, radius=float(group["radius"][0]), goal=None if goal is None else np.asarray(goal, dtype=np.float64))
        if agent == 0:
            robot = path
            fallback = group["fallback"].to_numpy().astype(bool)
        else:
            humans.append(path if has_goal else plots.AgentPath(xy=xy, radius=path.radius, goal=xy[-1].copy()))
    if robot is None:
        return None
    return robot, fallback, humans


# --- provenance ----------------------------------------------------------------------------------


def _seconds(value: float) -> str:
    whole = int(round(value))
    return f"{value:.1f} s ({whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d})"


def _json_block(value: Any) -> str:
    return "```json\n" + json.dumps(value, indent=2, sort_keys=True, default=str) + "\n```"


def _scalar(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)


def provenance_section(reproduce: Mapping[str, Any] | None, error: str | None = None) -> str:
    """Version, commands, stage times, dataset and model hashes, thresholds and configs."""
    if reproduce is None:
        return f"_No readable reproduce.json ({error or 'missing'}): commands, configs and timings unknown._"
    parts = [f"crowdlens version of the run: `{reproduce.get('crowdlens_version', DASH)}`; of this report: `{__version__}`."]
    commands = reproduce.get("commands") or []
    parts.append("### Commands\n\n" + ("```sh\n" + "\n".join(str(c) for c in commands) + "\n```" if commands else "_none recorded_"))
    stages = reproduce.get("stages") or []
    if stages:
        rows = [[str(s.get("name", DASH)), _seconds(float(s.get("seconds", 0.0))), f"`{s.get('command', '')}`"] for s in stages]
        total = sum(float(s.get("seconds", 0.0)) for s in stages)
        rows.append(["**total**", f"**{_seconds(total)}**", ""])
        parts.append("### Time per stage\n\n" + md_table(["stage", "wall time", "command"], rows, numeric=[False, True, False]))
    else:
        parts.append("### Time per stage\n\n_none recorded_")
    dataset = reproduce.get("dataset")
    if isinstance(dataset, Mapping) and dataset:
        rows = [[str(k), f"`{_scalar(v)}`"] for k, v in sorted(dataset.items())]
        parts.append("### Dataset\n\n" + md_table(["field", "value"], rows))
    models = reproduce.get("models")
    if isinstance(models, Mapping) and models:
        rows = []
        for name, info in sorted(models.items()):
            info = info if isinstance(info, Mapping) else {}
            wall = info.get("wall_time_s")
            rows.append([str(name), f"`{info.get('path', DASH)}`", f"`{info.get('sha256', DASH)}`", DASH if wall is None else _seconds(float(wall))])
        parts.append("### Models\n\n" + md_table(["model", "path", "sha256", "training time"], rows, numeric=[False, False, False, True]))
    thresholds = reproduce.get("novelty_thresholds")
    if isinstance(thresholds, Mapping) and thresholds:
        rows = [[str(q), f"{float(v):.4g}"] for q, v in sorted(thresholds.items(), key=lambda kv: float(kv[0]))]
        parts.append(
            "### ESM-NE thresholds\n\nQuantiles of the ensemble's novelty on the training states and the absolute thresholds they give.\n\n"
            + md_table(["quantile", "threshold"], rows, numeric=[True, True])
        )
    config = reproduce.get("config")
    parts.append("### Configuration\n\n<details><summary>reproduce config (JSON)</summary>\n\n" + _json_block(config) + "\n\n</details>")
    return "\n\n".join(parts)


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


def cells_section(cells: Sequence[Cell], results: Mapping[str, Metrics], manifests: Mapping[str, Mapping[str, Any]]) -> str:
    """Every expected cell with its status, plus evaluated directories the layout does not name."""
    expected = {c.name for c in cells}
    rows = []
    for cell in cells:
        m = results.get(cell.name)
        manifest = manifests.get(cell.name, {})
        rows.append([f"`{cell.name}`", NOT_RUN if m is None else str(m.episodes), f"`{manifest.get('config_hash', DASH)}`"])
    extra = sorted(set(results) - expected)
    for name in extra:
        rows.append([f"`{name}` (not in the layout)", str(results[name].episodes), f"`{manifests.get(name, {}).get('config_hash', DASH)}`"])
    ran = sum(c.name in results for c in cells)
    head = f"{ran} of {len(cells)} cells run" + (f"; {len(extra)} further evaluated directories." if extra else ".")
    if not rows:
        return head
    text = head + "\n\n" + md_table(["cell", "episodes", "config hash"], rows, numeric=[False, True, False])
    # Only the reproducible parts of each manifest: no timings, no creation times.
    kept = {
        name: {key: manifest[key] for key in ("config_hash", "config", "inputs") if key in manifest}
        for name, manifest in sorted(manifests.items())
    }
    if kept:
        text += "\n\n<details><summary>evaluation configs and model inputs per cell (JSON)</summary>\n\n" + _json_block(kept) + "\n\n</details>"
    return text


# --- I/O -----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunData:
    """What :func:`load_run` found in a run directory."""

    summary: pl.DataFrame
    """:data:`SUMMARY_SCHEMA`, one row per evaluated cell, run_id = the cell's directory name."""
    reproduce: dict[str, Any] | None
    reproduce_error: str | None
    manifests: dict[str, dict[str, Any]]


def _cell_dirs(eval_dir: Path) -> list[Path]:
    if not eval_dir.is_dir():
        return []
    # Dot-directories are an evaluation's staging area (renamed into place when complete).
    return sorted(d for d in eval_dir.iterdir() if d.is_dir() and not d.name.startswith(".") and (d / "episodes.parquet").is_file())


def load_run(run_dir: str | Path) -> RunData:
    """Read the summary of every cell under ``run_dir/eval``, reproduce.json and the cells' manifests."""
    run = Path(run_dir)
    frames = []
    manifests: dict[str, dict[str, Any]] = {}
    for cell_dir in _cell_dirs(run / "eval"):
        try:
            # The directory name identifies the cell, whatever run_id the file carries.
            frames.append(summarize(scan_runs(cell_dir / "episodes.parquet").with_columns(run_id=pl.lit(cell_dir.name))))
        except (OSError, pl.exceptions.PolarsError, CrowdlensError) as exc:
            logger.warning("skipping %s: %s", cell_dir, exc)
            continue
        manifest_path = cell_dir / "manifest.json"
        if manifest_path.is_file():
            try:
                manifests[cell_dir.name] = dict(json.loads(manifest_path.read_text()))
            except (OSError, ValueError) as exc:
                logger.warning("unreadable %s: %s", manifest_path, exc)
    summary = pl.concat(frames) if frames else SUMMARY_SCHEMA.to_frame()
    summary = summary.filter(pl.col("episodes") > 0)
    reproduce: dict[str, Any] | None = None
    error: str | None = None
    path = run / "reproduce.json"
    if path.is_file():
        try:
            reproduce = dict(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            error = f"unreadable: {exc}"
    else:
        error = "missing"
    return RunData(summary=summary, reproduce=reproduce, reproduce_error=error, manifests=manifests)


def _read_optional(path: Path) -> pl.DataFrame | None:
    if not path.is_file():
        return None
    try:
        return pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as exc:
        logger.warning("unreadable %s: %s", path, exc)
        return None


def _outcomes(episodes: pl.DataFrame | None) -> dict[int, str]:
    if episodes is None:
        return {}
    return {int(s): str(o) for s, o in episodes.select("episode_seed", pl.col("outcome").cast(pl.String)).iter_rows()}


def _dt_of(episodes: pl.DataFrame | None, seed: int) -> float | None:
    if episodes is None:
        return None
    row = episodes.filter(pl.col("episode_seed") == seed).select("nav_time", "steps")
    if row.height == 0:
        return None
    nav_time, steps = row.row(0)
    return float(nav_time) / int(steps) if steps and nav_time else None


def _seeds(frame: pl.DataFrame | None) -> set[int]:
    return set() if frame is None or "episode_seed" not in frame.columns else {int(s) for s in frame["episode_seed"].unique()}


def table3_section(run: Path, cells: Sequence[Cell], staging: Path, tsne_seed: int) -> tuple[str, dict[str, Any]]:
    """Pick the episode, draw its trajectories and the t-SNE of its latents; the Markdown and numbers."""
    found = [find_cell(cells, key) for key in paper.TABLE_III_KEYS]
    if found[0] is None or found[1] is None:
        return "_The layout has no Att-CQL / Att-CQL-LDM 4-human circle cells: not drawn._", {}
    cql_cell, ldm_cell = found[0], found[1]
    frames = {}
    for cell in (cql_cell, ldm_cell):
        base = run / "eval" / cell.name
        frames[cell.name] = {name: _read_optional(base / f"{name}.parquet") for name in ("episodes", "trajectories", "latents")}
    cql, ldm = frames[cql_cell.name], frames[ldm_cell.name]
    if cql["episodes"] is None:
        return f"_`{cql_cell.name}` not run: no collided episode to show._", {}
    available = (_seeds(cql["trajectories"]) | _seeds(cql["latents"])) & (_seeds(ldm["trajectories"]) | _seeds(ldm["latents"]))
    choice = pick_table3_seed(_outcomes(cql["episodes"]), _outcomes(ldm["episodes"]), available)
    if choice is None:
        return (
            f"_No episode in which Att-CQL collides has recorded trajectories or latents in both `{cql_cell.name}` and "
            f"`{ldm_cell.name}`: not drawn._",
            {},
        )
    seed = choice.seed
    dt = _dt_of(cql["episodes"], seed) or _dt_of(ldm["episodes"], seed)
    parts = [
        f"Episode seed **{seed}**: the smallest of {choice.candidates} seed(s) in which Att-CQL collides and both cells "
        f"recorded the episode, preferring one where Att-CQL-LDM succeeds (here it ends in **{choice.ldm_outcome or 'unknown'}**)."
    ]
    # Trajectories: the robot's goal is where a successful run ended (no goal column is stored).
    paths = {name: episode_paths(frames[name]["trajectories"], seed) for name in (cql_cell.name, ldm_cell.name)}
    outcomes = {cql_cell.name: "collision", ldm_cell.name: choice.ldm_outcome}
    goal = None
    for name, p in paths.items():
        if p is not None and outcomes[name] == "success":
            goal = p[0].goal if p[0].goal is not None else p[0].xy[-1].copy()
    panels = []
    titles = {cql_cell.name: "Att-CQL (without LDM)", ldm_cell.name: "Att-CQL-LDM (with LDM)"}
    for name, p in paths.items():
        if p is None:
            continue
        robot, fallback, humans = p
        robot = plots.AgentPath(xy=robot.xy, radius=robot.radius, goal=robot.goal if robot.goal is not None else goal)
        panels.append(plots.TrajectoryPanel(title=f"{titles[name]}: {outcomes[name] or '?'}", robot=robot, fallback=fallback, humans=tuple(humans), dt=dt))
    if panels:
        plots.save_png(plots.trajectories_figure(panels), staging / TABLE3_TRAJ_PNG)
        parts.append(
            f"![Table III trajectories]({TABLE3_TRAJ_PNG})\n\nRobot black, humans in colours, one circle per step "
            f"({'labels: time in s' if dt else 'labels: step'}); grey robot circles: the force-based fallback is in control. "
            "Stars: goals (humans: their last position; robot: where the successful run ended)."
        )
    else:
        parts.append("_No trajectories recorded for this episode: trajectory panel not drawn._")
    # Latents: one t-SNE over the training sample and both episodes.
    train = _read_optional(run / "models" / "sarl" / "train_latents.parquet")
    train_x = _latent_array(train["latent"]) if train is not None and train.height and "latent" in train.columns else None
    episodes = {name: episode_latents(frames[name]["latents"], seed) for name in (cql_cell.name, ldm_cell.name)}
    blocks = [(name, x) for name, x in episodes.items() if x is not None and len(x)]
    numbers: dict[str, Any] = {"seed": seed, "ldm_outcome": choice.ldm_outcome, "candidates": choice.candidates}
    dims = {x.shape[1] for _, x in blocks} | ({train_x.shape[1]} if train_x is not None else set())
    if not blocks:
        parts.append("_No latents recorded for this episode: latent panel not drawn._")
    elif len(dims) > 1:
        parts.append(f"_Latent dimensions differ ({sorted(dims)}): latent panel not drawn._")
    else:
        stacked = [train_x] if train_x is not None else []
        stacked += [x for _, x in blocks]
        embedding = tsne(np.concatenate(stacked), seed=tsne_seed)
        offset = 0 if train_x is None else len(train_x)
        train_xy = None if train_x is None else embedding[:offset]
        latent_paths = []
        for name, x in blocks:
            xy = embedding[offset : offset + len(x)]
            offset += len(x)
            p = paths.get(name)
            fallback = None if p is None else p[1][: len(x)]
            with_ldm = name == ldm_cell.name
            latent_paths.append(
                plots.LatentPath(
                    label="with LDM" if with_ldm else "without LDM",
                    xy=xy,
                    color=plots.LATENT_COLORS["with" if with_ldm else "without"],
                    fallback=fallback,
                )
            )
        plots.save_png(plots.latent_figure(train_xy, latent_paths, dt=dt), staging / TABLE3_TSNE_PNG)
        numbers["tsne_points"] = int(sum(len(s) for s in stacked))
        train_text = f"{len(train_x)} training latents (green)" if train_x is not None else "no training latents (train_latents.parquet missing)"
        parts.append(
            f"![Table III latents]({TABLE3_TSNE_PNG})\n\nt-SNE (exact, perplexity 30, seed {tsne_seed}) of {train_text} and the "
            "episode's latent path with LDM (blue) and without (red); grey centres: steps in fallback."
        )
    return "\n\n".join(parts), numbers


def _check_out_dir(final: Path) -> None:
    if final.exists() and (not final.is_dir() or (any(final.iterdir()) and not (final / "README.md").is_file())):
        raise CrowdlensError(f"{final} exists and is not a report directory; choose another --out or remove it")


def _replace_dir(staging: Path, final: Path) -> None:
    """Move the finished ``staging`` directory to ``final``, replacing a previous report."""
    old = None
    if final.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".old", dir=final.parent))
        os.replace(final, old / final.name)
    os.replace(staging, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _figure(
    staging: Path, filename: str, alt: str, has_data: bool, draw: Callable[[], Figure], missing: str
) -> str:
    if not has_data:
        return f"_{missing}_"
    plots.save_png(draw(), staging / filename)
    return f"![{alt}]({filename})"


def build_report(
    run_dir: str | Path,
    out_dir: str | Path,
    *,
    cells: Sequence[Cell] | None = None,
    discussion: str | None = None,
    tsne_seed: int = 0,
) -> Path:
    """Write the reproduction report of ``run_dir`` into ``out_dir`` (see the module docstring).

    Args:
        run_dir: a ``crowdlens reproduce`` output directory; any part may be missing.
        out_dir: the report directory; replaced if it holds a previous report.
        cells: the cells the protocol expects (``crowdlens.experiments.protocol.paper_cells()``);
            None lays out the evaluated cells found (missing published rows are still marked).
        discussion: Markdown paragraph(s) for the "Discussion" section, written by a person
            after reading the numbers; None leaves a placeholder.
        tsne_seed: seed of the Table III t-SNE.

    Returns:
        The path of ``out_dir/README.md``.

    Raises:
        CrowdlensError: ``out_dir`` exists and is not a report directory.
    """
    run = Path(run_dir)
    final = Path(out_dir)
    _check_out_dir(final)
    data = load_run(run)
    thresholds = novelty_thresholds_of(data.reproduce)
    layout: list[Cell] = list(cells) if cells is not None else list(infer_cells(data.summary, thresholds))
    results = results_by_cell(data.summary)

    final.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".part", dir=final.parent))
    try:
        table1 = compare(paper.TABLE_I, layout, results)
        table2 = compare(paper.TABLE_II, layout, results)
        settings = fig3_results(layout, results)
        curves = {h: tradeoff(layout, results, h, thresholds) for h in (4, 6, 8)}
        t1 = table1_findings(table1)
        att_cql, force4 = table1[0], table1[3]

        fig3 = _figure(staging, FIG3_PNG, "Fig. 3", any(s.ours is not None for s in settings),
                       lambda: plots.outcome_figure(fig3_panels(settings)), "No Fig. 3 cell was run: figure not drawn.")  # fmt: skip
        fig4 = _figure(staging, FIG4_PNG, "Fig. 4", _has_data(curves[4]), lambda: plots.tradeoff_figure([tradeoff_panel(curves[4])]),
                       "No 4-human circle cell with a successful episode: figure not drawn.")  # fmt: skip
        fig5 = _figure(staging, FIG5_PNG, "Fig. 5", _has_data(curves[6]) or _has_data(curves[8]),
                       lambda: plots.tradeoff_figure([tradeoff_panel(curves[6]), tradeoff_panel(curves[8])]),
                       "No 6- or 8-human circle cell with a successful episode: figure not drawn.")  # fmt: skip
        table3, table3_numbers = table3_section(run, layout, staging, tsne_seed)

        numbers = _numbers(table1, table2, settings, curves, table3_numbers)
        ran = sum(c.name in results for c in layout)
        headline = [
            t1[0],
            t1[1],
            *(
                f"Figs. 4–5, {h} humans — best RT at CR < {100 * paper.TRADEOFF_CR_LEVEL:g} %: LDM "
                f"{_point_text(best_rt_below(curves[h].ldm, paper.TRADEOFF_CR_LEVEL))}, ensemble "
                f"{_point_text(best_rt_below(curves[h].esm, paper.TRADEOFF_CR_LEVEL))}."
                for h in (4, 6, 8)
            ),
        ]
        intro = (
            f"Reproduction of *Risk-Sensitive Mobile Robot Navigation in Crowded Environment via Offline Reinforcement "
            f"Learning* (§V) from the run directory `{run.name}`: {ran} of {len(layout)} cells evaluated. Our numbers "
            f"are set beside the paper's; every sentence below is computed from the tables. Cells read "
            f"\"ours / paper (ours − paper)\"; rates are fractions of episodes, RT is the mean navigation time of the "
            f"successful episodes, CT the mean time per decision."
        )
        body: list[tuple[str, str, str]] = [  # (anchor, heading, Markdown)
            ("summary", "Summary", _bullets(headline)),
            ("table-i", "Table I: 4-human circle crossing (δ = m − 0.5σ)", comparison_table(table1) + "\n\n" + _bullets(t1)),
            (
                "table-ii",
                "Table II: GCN encoder",
                "4-human circle crossing.\n\n" + comparison_table(table2) + "\n\n" + _bullets(table2_findings(table2, att_cql, force4)),
            ),
            (
                "fig-3",
                "Fig. 3: nine settings",
                "Att-CQL, Att-CQL-LDM (δ = m − 0.5σ) and the force-based policy in circle crossing, street crossing and "
                "circle crossing with static humans, with 4, 6 and 8 humans. Green: success, yellow: timeout, red: "
                "collision; RT above the bars. The paper shows these bars only as a figure; the two numbers its text "
                "states are compared below.\n\n" + fig3 + "\n\n" + _bullets(fig3_findings(settings)) + "\n\n" + fig3_table(settings),
            ),
            (
                "fig-4",
                "Fig. 4: safety–efficiency, 4 humans",
                f"CR against RT over the detectors' thresholds (paper: {paper.TRADEOFF_RANGES[4]}). Filled markers: "
                "ours; hollow: the paper's.\n\n" + fig4 + "\n\n" + _bullets(tradeoff_findings(curves[4])) + "\n\n"
                + tradeoff_table(curves[4]),
            ),
            (
                "fig-5",
                "Fig. 5: safety–efficiency, 6 and 8 humans",
                f"Paper: {paper.TRADEOFF_RANGES[6]}. Filled markers: ours; hollow: the paper's.\n\n" + fig5
                + "".join(
                    f"\n\n### {h} humans\n\n" + _bullets(tradeoff_findings(curves[h])) + "\n\n" + tradeoff_table(curves[h])
                    for h in (6, 8)
                ),
            ),
            ("table-iii", "Table III: one collision of Att-CQL, with and without LDM", table3),
            (
                "discussion",
                "Discussion",
                discussion.strip() if discussion else "_Not written yet: pass `discussion=` to `build_report`._",
            ),
            ("provenance", "Provenance", provenance_section(data.reproduce, data.reproduce_error)),
            ("cells", "Cells", cells_section(layout, results, data.manifests)),
        ]
        contents = _bullets([f"[{heading}](#{anchor})" for anchor, heading, _ in body])
        sections = ["# crowdlens reproduction report", intro, "## Contents\n\n" + contents]
        sections += [f'<a id="{anchor}"></a>\n\n## {heading}\n\n{text}' for anchor, heading, text in body]
        (staging / "README.md").write_text("\n\n".join(sections) + "\n", encoding="utf-8")
        (staging / "numbers.json").write_text(json.dumps(numbers, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        _replace_dir(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return final / "README.md"


def _metrics_dict(m: Metrics | None) -> dict[str, Any] | None:
    if m is None:
        return None
    return {"episodes": m.episodes, "sr": m.sr, "tr": m.tr, "cr": m.cr, "rt": m.rt, "ct": m.ct, "fallback": m.fallback}


def _sweep_dict(p: SweepPoint | None) -> dict[str, Any] | None:
    return None if p is None else {"cell": p.cell, "label": p.label, **(_metrics_dict(p.ours) or {})}


def _numbers(
    table1: Sequence[Compared],
    table2: Sequence[Compared],
    settings: Sequence[SettingResult],
    curves: Mapping[int, Tradeoff],
    table3: Mapping[str, Any],
) -> dict[str, Any]:
    """The headline numbers (``numbers.json``): what the prose says, machine-readable."""
    by1 = _by_method(table1)
    cql, ldm = by1[("cql", None)], by1[("cql-ldm", -0.5)]
    level = paper.TRADEOFF_CR_LEVEL
    return {
        "table1": {r.paper.label: {"cell": r.cell, "ours": _metrics_dict(r.ours)} for r in table1},
        "table2": {r.paper.label: {"cell": r.cell, "ours": _metrics_dict(r.ours)} for r in table2},
        "table1_cr_reduction": {
            "ours": cr_reduction(_ours(cql, "cr"), _ours(ldm, "cr")),
            "paper": cr_reduction(cql.paper.cr, ldm.paper.cr),
        },
        "fig3_speedups": [
            {"scenario": c.scenario, "humans": c.humans, "paper_s": c.seconds, "ours_s": ours} for c, ours in fig3_speedups(settings)
        ],
        "tradeoff_best_rt_below_cr": {
            str(h): {
                "cr_level": level,
                "ldm": _sweep_dict(best_rt_below(t.ldm, level)),
                "esm": _sweep_dict(best_rt_below(t.esm, level)),
                "verdict": compare_best(best_rt_below(t.ldm, level), best_rt_below(t.esm, level)),
            }
            for h, t in curves.items()
        },
        "table3": dict(table3),
    }
