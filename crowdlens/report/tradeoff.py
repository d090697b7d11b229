"""Figs. 4–5: the detectors' safety–efficiency curves over their thresholds, with Force and CQL.

The paper's curves (its LDM over k, ESM-NE over quantiles) are drawn beside ours beyond the
paper: the default LDM's gate and filter over k, and every detector at its calibrated threshold
(stars). The default detector is compared with ESM-NE at equal collision rate (the lowest RT each
reaches with CR at most 1, 2, …, 5 %) and with Force at Force's CR + 1 point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell, k_text
from crowdlens.report.load import Metrics, find_cell, same_threshold
from crowdlens.report.markdown import DASH, NOT_RUN, md_table, num, pct, versus_interval, with_interval
from crowdlens.viz import plots

FIG4_PNG = "fig4_tradeoff.png"

FIG5_PNG = "fig5_tradeoff.png"


@dataclass(frozen=True, slots=True)
class SweepPoint:
    """One threshold of a detector's sweep."""

    detector: str
    """``ldm`` (the paper's LDM), ``esm`` (the ensemble novelty estimator, ESM-NE), ``default``
    (the default LDM's gate) or ``filter`` (its action filter)."""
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
    default_gate: tuple[SweepPoint, ...] = ()
    """The default LDM's gate over k (beyond the paper)."""
    default_filter: tuple[SweepPoint, ...] = ()
    """The default LDM's action filter over k."""
    calibrated: tuple[SweepPoint, ...] = ()
    """Every detector at its calibrated threshold (``detector`` says which)."""

    def with_calibrated(self, detector: str) -> tuple[SweepPoint, ...]:
        """A detector's whole curve: its sweep and its calibrated point."""
        sweep = {"ldm": self.ldm, "esm": self.esm, "default": self.default_gate, "filter": self.default_filter}[detector]
        return sweep + tuple(p for p in self.calibrated if p.detector == detector)


CALIBRATED_DETECTOR: dict[tuple[str, str | None], str] = {
    ("cql-ldm", "paper"): "ldm",
    ("cql-ldm", "default"): "default",
    ("cql-ldm-filter", "default"): "filter",
    ("cql-esm-ne", None): "esm",
}
"""(method, LDM variant) of a calibrated cell → its detector's curve."""

EQUAL_CR_LEVELS = (0.01, 0.02, 0.03, 0.04, 0.05)
"""The collision rates at which the default detector and ESM-NE are compared."""
FORCE_CR_MARGIN = 0.01
"""The default detector against Force: its lowest RT with CR at most Force's CR + this."""


def _esm_label(quantile: float | None, threshold: float | None) -> str:
    parts = []
    if quantile is not None:
        parts.append(f"q{quantile:.2f}")
    if threshold is not None:
        parts.append(f"{threshold:.3g}")
    return " / ".join(parts) if parts else "?"


def tradeoff(cells: Sequence[Cell], results: Mapping[str, Metrics], humans: int, novelty_thresholds: Mapping[float, float]) -> Tradeoff:
    """The LDM and ESM-NE sweeps at ``humans`` (circle crossing, attention encoder) with Force and CQL."""
    ldm: list[SweepPoint] = []
    esm: list[SweepPoint] = []
    gate: list[SweepPoint] = []
    filt: list[SweepPoint] = []
    calibrated: list[SweepPoint] = []
    for cell in cells:
        if (cell.encoder, cell.scenario, cell.humans) != ("sarl", "circle", humans):
            continue
        ours = results.get(cell.name)
        if cell.calibrated:
            detector = CALIBRATED_DETECTOR.get((cell.method.name, cell.ldm))
            if detector is not None:
                calibrated.append(SweepPoint(detector, "calibrated", math.inf, cell.name, ours))
        elif cell.method.name == "cql-ldm" and cell.k is not None:
            point = SweepPoint("ldm" if cell.ldm == "paper" else "default", f"k={k_text(cell.k)}", cell.k, cell.name, ours)
            (ldm if cell.ldm == "paper" else gate).append(point)
        elif cell.method.name == "cql-ldm-filter" and cell.k is not None:
            filt.append(SweepPoint("filter", f"k={k_text(cell.k)}", cell.k, cell.name, ours))
        elif cell.method.name == "cql-esm-ne":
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
        default_gate=tuple(sorted(gate, key=lambda p: p.order)),
        default_filter=tuple(sorted(filt, key=lambda p: p.order)),
        calibrated=tuple(calibrated),
    )


class _Plottable(NamedTuple):
    """A sweep point that ran and has an RT, with its CR and RT."""

    point: SweepPoint
    cr: float
    rt: float


def _plottable(points: Sequence[SweepPoint]) -> list[_Plottable]:
    return [_Plottable(p, p.ours.cr, p.ours.rt) for p in points if p.ours is not None and p.ours.rt is not None]


def _ran(points: Sequence[SweepPoint]) -> bool:
    return any(p.ours is not None for p in points)


def best_rt_below(points: Sequence[SweepPoint], cr_level: float, *, inclusive: bool = False) -> SweepPoint | None:
    """The point with the lowest RT among those with CR < ``cr_level`` (≤ if ``inclusive``; first in sweep order on ties)."""
    below = [p for p in _plottable(points) if p.cr < cr_level or (inclusive and p.cr <= cr_level + 1e-12)]
    return min(below, key=lambda p: p.rt).point if below else None


def _rt(point: SweepPoint | None) -> float | None:
    return None if point is None or point.ours is None else point.ours.rt


def equal_cr(t: Tradeoff, detector: str, levels: Sequence[float] = EQUAL_CR_LEVELS) -> list[dict[str, Any]]:
    """Per CR level: the lowest RT of ``detector``'s whole curve and of ESM-NE's with CR at most the level."""
    mine, esm = t.with_calibrated(detector), t.with_calibrated("esm")
    return [
        {
            "cr_level": level,
            detector: _rt(best_rt_below(mine, level, inclusive=True)),
            "esm": _rt(best_rt_below(esm, level, inclusive=True)),
        }
        for level in levels
    ]


def versus_force(t: Tradeoff, detector: str, margin: float = FORCE_CR_MARGIN) -> dict[str, Any] | None:
    """``detector``'s lowest RT with CR at most Force's CR + ``margin``, and how much faster than Force it is (s)."""
    if t.force is None or t.force.rt is None:
        return None
    best = best_rt_below(t.with_calibrated(detector), t.force.cr + margin, inclusive=True)
    rt = _rt(best)
    return {
        "force_cr": t.force.cr,
        "force_rt": t.force.rt,
        "cr_level": t.force.cr + margin,
        "rt": rt,
        "cell": None if best is None else best.cell,
        "faster_s": None if rt is None else t.force.rt - rt,
    }


def _equal_cr_line(t: Tradeoff, detector: str, name: str) -> str:
    missing = [who for who, points in ((name, t.with_calibrated(detector)), ("ESM-NE", t.with_calibrated("esm"))) if not _ran(points)]
    if missing:
        return f"{name} vs ESM-NE at equal CR: not computable ({' and '.join(missing)} not run)."
    rows = equal_cr(t, detector)
    parts, wins, both = [], 0, 0
    for row in rows:
        mine, esm = row[detector], row["esm"]
        parts.append(f"≤ {100 * row['cr_level']:g} %: {num(mine, 2)} / {num(esm, 2)} s")
        if mine is not None and esm is not None:
            both += 1
            wins += int(mine < esm)
    only = sum(row[detector] is not None and row["esm"] is None for row in rows)
    return (
        f"{name} vs ESM-NE at equal CR (lowest RT with CR at most the level, {name} / ESM-NE): " + "; ".join(parts) + f" — "
        f"{name} is faster at {wins} of the {both} levels both reach" + (f", and alone reaches {only} more" if only else "") + "."
    )


def _force_line(t: Tradeoff, detector: str, name: str) -> str | None:
    vs = versus_force(t, detector)
    if vs is None:
        return None
    if not _ran(t.with_calibrated(detector)):
        return f"{name} vs Force: not computable ({name} not run)."
    if vs["rt"] is None:
        return f"{name} has no point with CR ≤ {vs['cr_level']:.3f} (Force's CR + {100 * FORCE_CR_MARGIN:g} pt)."
    gain = vs["faster_s"]
    verdict = f"faster by {gain:.2f} s" if gain >= 0 else f"slower by {-gain:.2f} s"
    return (
        f"{name} at CR ≤ {vs['cr_level']:.3f} (Force's CR + {100 * FORCE_CR_MARGIN:g} pt): {vs['rt']:.2f} s, "
        f"{verdict} than Force's {vs['force_rt']:.2f} s."
    )


def beyond_paper_findings(t: Tradeoff) -> list[str]:
    """The default LDM's gate and filter against ESM-NE at equal CR and against Force."""
    if not (t.with_calibrated("default") or t.with_calibrated("filter")):
        return [f"No default-detector cell at {t.humans} humans."]
    lines = [_equal_cr_line(t, "default", "default LDM gate"), _equal_cr_line(t, "filter", "default LDM filter")]
    lines += [line for line in (_force_line(t, "default", "Default LDM gate"), _force_line(t, "filter", "Default LDM filter")) if line]
    for p in t.calibrated:
        if p.ours is not None:
            lines.append(f"Calibrated {p.cell}: CR {p.ours.cr:.3f}, RT {num(p.ours.rt, 2)} s, fallback share {pct(p.ours.fallback)}.")
    return lines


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


def sweep_text(points: Sequence[SweepPoint], point: SweepPoint | None) -> str:
    """:func:`point_text` of ``point``, one of ``points``; ``not run`` when no cell of that sweep ran, which "none" would hide."""
    return point_text(point) if _ran(points) else "not run"


def best_rt_below_text(points: Sequence[SweepPoint], cr_level: float) -> str:
    """:func:`sweep_text` of :func:`best_rt_below`."""
    return sweep_text(points, best_rt_below(points, cr_level))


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


def _both_ran(t: Tradeoff) -> bool:
    """Whether both detectors' sweeps have a cell run: the paper's claims compare the two."""
    return _ran(t.ldm) and _ran(t.esm)


def tradeoff_verdict(t: Tradeoff, cr_level: float) -> str:
    """:func:`compare_best` of the two detectors' best RT below ``cr_level``; ``not run`` unless :func:`_both_ran`."""
    if not _both_ran(t):
        return "not run"
    return compare_best(best_rt_below(t.ldm, cr_level), best_rt_below(t.esm, cr_level))


_NOT_RUN_VERDICT = "a detector's sweep was not run: the claim cannot be tested"
_VERDICT = {
    "ldm": "the LDM detector is faster: agrees with the paper",
    "ldm only": "only the LDM detector gets there: agrees with the paper",
    "esm": "the ensemble is faster: contradicts the paper",
    "esm only": "only the ensemble gets there: contradicts the paper",
    "tie": "equally fast: neither confirms nor contradicts",
    "neither": "neither detector gets there: the claim cannot be tested",
    "not run": _NOT_RUN_VERDICT,
}


def tradeoff_findings(t: Tradeoff, cr_level: float = paper.TRADEOFF_CR_LEVEL) -> list[str]:
    level = f"{100 * cr_level:g} %"
    lines = [
        f"Paper ({t.humans} humans): {paper.TRADEOFF_CLAIMS[t.humans]}.",
        f"Best RT at CR < {level}: LDM {best_rt_below_text(t.ldm, cr_level)}; ensemble {best_rt_below_text(t.esm, cr_level)} — "
        f"{_VERDICT[tradeoff_verdict(t, cr_level)]}.",
    ]
    if t.humans == 4:
        ldm_hi, esm_hi = best_rt_at_or_above(t.ldm, cr_level), best_rt_at_or_above(t.esm, cr_level)
        verdict = compare_best(ldm_hi, esm_hi) if _both_ran(t) else "not run"
        text = {
            "esm": "the ensemble is faster: agrees with the paper",
            "esm only": "only the ensemble has such points",
            "ldm": "the LDM detector is faster: unlike the paper",
            "ldm only": "only the LDM detector has such points",
            "tie": "equally fast",
            "neither": "no point of either detector",
            "not run": _NOT_RUN_VERDICT,
        }[verdict]
        lines.append(f"Best RT at CR ≥ {level}: LDM {sweep_text(t.ldm, ldm_hi)}; ensemble {sweep_text(t.esm, esm_hi)} — {text}.")
    lines.append(f"Lowest CR reached: LDM {sweep_text(t.ldm, lowest_cr(t.ldm))}; ensemble {sweep_text(t.esm, lowest_cr(t.esm))}.")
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
    for name, points in (
        ("LDM (δ = m + kσ)", t.ldm),
        ("ESM-NE (quantile / threshold)", t.esm),
        ("default LDM gate (δ = m + kσ)", t.default_gate),
        ("default LDM filter (δ = m + kσ)", t.default_filter),
    ):
        for p in points:
            rows.append([name, p.label, *_metric_cells(p.ours)])
    calibrated_names = {"ldm": "paper's LDM gate", "default": "default LDM gate", "filter": "default LDM filter", "esm": "ESM-NE"}
    for p in t.calibrated:
        rows.append([calibrated_names[p.detector], p.label, *_metric_cells(p.ours)])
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
    for star in _plottable(t.calibrated):
        color = plots.DETECTOR_COLORS[star.point.detector]
        markers.append(plots.Marker(name=f"calibrated ({star.point.detector})", cr=star.cr, rt=star.rt, color=color, marker="*"))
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
            curve("paper's LDM (gate)", plots.DETECTOR_COLORS["ldm"], t.ldm),
            curve("ensemble novelty (ESM-NE)", plots.DETECTOR_COLORS["esm"], t.esm),
            curve("default LDM (gate)", plots.DETECTOR_COLORS["default"], t.default_gate),
            curve("default LDM (filter)", plots.DETECTOR_COLORS["filter"], t.default_filter),
        ),
        markers=tuple(markers),
        cr_level=paper.TRADEOFF_CR_LEVEL,
    )


def has_data(t: Tradeoff) -> bool:
    ours = [t.force, t.cql] + [p.ours for p in t.ldm + t.esm + t.default_gate + t.default_filter + t.calibrated]
    return any(m is not None and m.rt is not None for m in ours)
