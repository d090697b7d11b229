"""Fig. 3: Att-CQL, Att-CQL-LDM and Force in the nine settings (outcome bars, table, findings)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell, Key
from crowdlens.report.load import Metrics, find_cell
from crowdlens.report.markdown import DASH, NOT_RUN, md_table, pct, with_interval
from crowdlens.viz import plots

FIG3_PNG = "fig3_settings.png"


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
                # Our LDM row is the default detector at its calibrated threshold (the paper's: its LDM at k).
                key: Key = (method, encoder, scenario, humans, None, "default", True)
                if k is None:
                    key = (method, encoder, scenario, humans, None, None, False)
                cell = find_cell(cells, key)
                out.append(SettingResult(scenario, humans, label, cell.name if cell else None, results.get(cell.name) if cell else None))
    return out


def fig3_table(settings: Sequence[SettingResult]) -> str:
    rows = []
    for s in settings:
        m = s.ours
        rows.append(
            [s.scenario, str(s.humans), s.label]
            + (
                [DASH] * 5 + [NOT_RUN]
                if m is None
                else [
                    with_interval(m.sr, m.sr_ci, 3, m.std("sr")),
                    with_interval(m.tr, m.tr_ci, 3, m.std("tr")),
                    with_interval(m.cr, m.cr_ci, 3, m.std("cr")),
                    with_interval(m.rt, m.rt_ci, 2, m.std("rt")),
                    pct(m.fallback),
                    str(m.episodes),
                ]
            )
        )
    headers = ["scenario", "humans", "method", "SR [95 %]", "TR [95 %]", "CR [95 %]", "RT [s] [95 %]", "fallback share", "episodes"]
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
    pairs: list[tuple[str, int, Metrics | None, Metrics | None, Metrics | None]] = []  # (scenario, humans, Att-CQL, LDM, Force)
    for scenario, _ in paper.FIG3_SCENARIOS:
        for humans in paper.FIG3_HUMANS:
            cql, ldm, force = (_setting(settings, scenario, humans, label) for label, *_ in paper.FIG3_METHODS)
            pairs.append((scenario, humans, cql, ldm, force))
    both = [(s, h, c, l_) for s, h, c, l_, _ in pairs if c is not None and l_ is not None]
    if both:
        fewer = [f"{h}-human {s}" for s, h, c, l_ in both if l_.cr < c.cr]
        others = [f"{h}-human {s}" for s, h, c, l_ in both if not l_.cr < c.cr]
        lines.append(
            f"Att-CQL-LDM collides less than Att-CQL in {len(fewer)} of {len(both)} settings run (paper: all 9)"
            + (f"; not in: {', '.join(others)}." if others else ".")
        )
    quick = [(s, h, l_.rt, f.rt) for s, h, _, l_, f in pairs if l_ is not None and f is not None and l_.rt is not None and f.rt is not None]
    if quick:
        slower = [f"{h}-human {s}" for s, h, ldm_rt, force_rt in quick if not ldm_rt < force_rt]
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
