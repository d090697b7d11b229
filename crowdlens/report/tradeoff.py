"""Figs. 4–5: the detectors' safety–efficiency curves over their thresholds, with Force and CQL."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell
from crowdlens.report.load import Metrics, find_cell, same_threshold
from crowdlens.report.markdown import DASH, NOT_RUN, md_table, num, pct, versus_interval, with_interval
from crowdlens.viz import plots

FIG4_PNG = "fig4_tradeoff.png"

FIG5_PNG = "fig5_tradeoff.png"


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


def tradeoff(cells: Sequence[Cell], results: Mapping[str, Metrics], humans: int, novelty_thresholds: Mapping[float, float]) -> Tradeoff:
    """The LDM and ESM-NE sweeps at ``humans`` (circle crossing, attention encoder) with Force and CQL."""
    ldm, esm = [], []
    for cell in cells:
        if (cell.encoder, cell.scenario, cell.humans) != ("sarl", "circle", humans):
            continue
        ours = results.get(cell.name)
        if cell.method.name == "cql-ldm" and cell.k is not None and cell.ldm == "paper":
            ldm.append(SweepPoint("ldm", f"k={cell.k:+.1f}", cell.k, cell.name, ours))
        elif cell.method.name == "cql-esm-ne" and not cell.calibrated:
            q = cell.novelty_quantile
            threshold = ours.novelty_threshold if ours is not None and ours.novelty_threshold is not None else None
            if threshold is None and q is not None:
                threshold = next((v for key, v in novelty_thresholds.items() if same_threshold(key, q)), None)
            order = q if q is not None else (threshold if threshold is not None else math.inf)
            esm.append(SweepPoint("esm", _esm_label(q, threshold), order, cell.name, ours))
    force = find_cell(cells, ("force", None, "circle", humans, None, None, False))
    cql = find_cell(cells, ("cql", "sarl", "circle", humans, None, None, False))
    return Tradeoff(
        humans=humans,
        ldm=tuple(sorted(ldm, key=lambda p: p.order)),
        esm=tuple(sorted(esm, key=lambda p: p.order)),
        force=results.get(force.name) if force else None,
        cql=results.get(cql.name) if cql else None,
        published=tuple(p for p in paper.TRADEOFF_POINTS if p.humans == humans),
    )


class _Plottable(NamedTuple):
    """A sweep point that ran and has an RT, with its CR and RT."""

    point: SweepPoint
    cr: float
    rt: float


def _plottable(points: Sequence[SweepPoint]) -> list[_Plottable]:
    return [_Plottable(p, p.ours.cr, p.ours.rt) for p in points if p.ours is not None and p.ours.rt is not None]


def best_rt_below(points: Sequence[SweepPoint], cr_level: float) -> SweepPoint | None:
    """The point with the lowest RT among those with CR < ``cr_level`` (first in sweep order on ties)."""
    below = [p for p in _plottable(points) if p.cr < cr_level]
    return min(below, key=lambda p: p.rt).point if below else None


def best_rt_at_or_above(points: Sequence[SweepPoint], cr_level: float) -> SweepPoint | None:
    above = [p for p in _plottable(points) if p.cr >= cr_level]
    return min(above, key=lambda p: p.rt).point if above else None


def lowest_cr(points: Sequence[SweepPoint]) -> SweepPoint | None:
    """The point with the lowest CR (the lowest RT among equals)."""
    run = _plottable(points)
    return min(run, key=lambda p: (p.cr, p.rt)).point if run else None


def point_text(point: SweepPoint | None) -> str:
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
        f"Best RT at CR < {level}: LDM {point_text(ldm_best)}; ensemble {point_text(esm_best)} — "
        f"{_VERDICT[compare_best(ldm_best, esm_best)]}.",
    ]
    if t.humans == 4:
        ldm_hi, esm_hi = best_rt_at_or_above(t.ldm, cr_level), best_rt_at_or_above(t.esm, cr_level)
        verdict = compare_best(ldm_hi, esm_hi)
        text = {
            "esm": "the ensemble is faster: agrees with the paper",
            "esm only": "only the ensemble has such points",
            "ldm": "the LDM detector is faster: unlike the paper",
            "ldm only": "only the LDM detector has such points",
            "tie": "equally fast",
            "neither": "no point of either detector",
        }[verdict]
        lines.append(f"Best RT at CR ≥ {level}: LDM {point_text(ldm_hi)}; ensemble {point_text(esm_hi)} — {text}.")
    lines.append(f"Lowest CR reached: LDM {point_text(lowest_cr(t.ldm))}; ensemble {point_text(lowest_cr(t.esm))}.")
    ran = sum(p.ours is not None for p in t.ldm + t.esm)
    lines.append(f"{ran} of {len(t.ldm) + len(t.esm)} sweep cells run; points without a successful episode have no RT and are not drawn.")
    for p in t.published:
        if p.label.startswith("Force"):
            ours = t.force
            ours_text = DASH if ours is None else f"CR {ours.cr:.3f}, RT {num(ours.rt, 2)} s"
            lines.append(f"Force-based at {t.humans} humans: ours {ours_text}; paper CR {p.cr:.2f}, RT {p.rt:.2f} s.")
    return lines


def _metric_cells(m: Metrics | None) -> list[str]:
    if m is None:
        return [DASH] * 4 + [NOT_RUN]
    return [
        with_interval(m.sr, m.sr_ci, 3, m.std("sr")),
        with_interval(m.cr, m.cr_ci, 3, m.std("cr")),
        with_interval(m.rt, m.rt_ci, 2, m.std("rt")),
        pct(m.fallback),
        str(m.episodes),
    ]


def _published_cell(value: float, digits: int, ours: Metrics | None, attr: str) -> str:
    """A published value, marked within / outside our interval for the same configuration when we ran it."""
    verdict = versus_interval(value, ours.interval(attr)) if ours is not None else None
    return f"{value:.{digits}f}" + (f" ({verdict} ours)" if verdict else "")


def tradeoff_table(t: Tradeoff) -> str:
    rows = []
    for name, points in (("LDM (δ = m + kσ)", t.ldm), ("ESM-NE (quantile / threshold)", t.esm)):
        for p in points:
            rows.append([name, p.label, *_metric_cells(p.ours)])
    for name, m in (("Force-based", t.force), ("Att-CQL (no detector)", t.cql)):
        rows.append([name, DASH, *_metric_cells(m)])
    for pub in t.published:
        ours = t.force if pub.label.startswith("Force") else t.cql if pub.label.startswith("Att-CQL") else None
        rows.append([pub.label, DASH, DASH, _published_cell(pub.cr, 2, ours, "cr"), _published_cell(pub.rt, 2, ours, "rt"), DASH, "paper"])
    headers = ["detector", "threshold", "SR [95 %]", "CR [95 %]", "RT [s] [95 %]", "fallback share", "episodes"]
    return md_table(headers, rows, numeric=[False, False, True, True, True, True, True])


def tradeoff_panel(t: Tradeoff) -> plots.TradeoffPanel:
    def curve(name: str, color: str, points: Sequence[SweepPoint]) -> plots.Curve:
        run = _plottable(points)
        return plots.Curve(name=name, color=color, points=tuple(plots.CurvePoint(label=p.point.label, cr=p.cr, rt=p.rt) for p in run))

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
        curves=(
            curve("LDM detector", plots.DETECTOR_COLORS["ldm"], t.ldm),
            curve("ensemble novelty (ESM-NE)", plots.DETECTOR_COLORS["esm"], t.esm),
        ),
        markers=tuple(markers),
        cr_level=paper.TRADEOFF_CR_LEVEL,
    )


def has_data(t: Tradeoff) -> bool:
    ours = [t.force, t.cql] + [p.ours for p in t.ldm + t.esm]
    return any(m is not None and m.rt is not None for m in ours)
