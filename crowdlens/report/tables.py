"""Tables I and II: the published rows with ours beside them, and the comparison in sentences."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell
from crowdlens.report.load import Metrics, find_cell
from crowdlens.report.markdown import DASH, NOT_RUN, md_table, pct, signed, versus_interval, with_interval

REAL_TIME_MS = 10.0
"""§V-C1: every variant computed a decision in under 10 ms, "capable of running in real-time"."""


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


def ours_value(compared: Compared, attr: str) -> float | None:
    return None if compared.ours is None else getattr(compared.ours, attr)


def ours_interval(compared: Compared, attr: str) -> tuple[float, float] | None:
    return None if compared.ours is None else compared.ours.interval(attr)


def comparison_table(rows: Sequence[Compared]) -> str:
    """Cells read "ours [95 % interval] / paper (ours − paper, within|outside)"; rows not run read "— / paper".

    "within" says the paper's value lies inside our interval (the difference is not
    distinguishable from sampling noise over our episodes), "outside" that it does not. CT
    has no interval.
    """
    headers = ["method"] + [f"{h} ours / paper (Δ)" for h, *_ in TABLE_METRICS] + ["fallback share (ours)", "episodes"]
    body = []
    for row in rows:
        cells = [row.paper.label]
        for _, attr, ours_digits, paper_digits in TABLE_METRICS:
            ours, published = ours_value(row, attr), getattr(row.paper, attr)
            interval = ours_interval(row, attr)
            std = None if row.ours is None else row.ours.std(attr)
            text = f"{with_interval(ours, interval, ours_digits, std)} / {published:.{paper_digits}f}"
            if ours is not None:
                verdict = versus_interval(published, interval)
                text += f" ({signed(ours - published, ours_digits)}{', ' + verdict if verdict else ''})"
            cells.append(text)
        cells.append(DASH if row.ours is None else pct(row.ours.fallback))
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
        values = [(row.paper.label, ours_value(row, attr), getattr(row.paper, attr)) for row in rows]
        gaps = [(label, ours - published, published) for label, ours, published in values if ours is not None]
        if not gaps:
            continue
        name = header.split(" ")[0]
        largest = max(gaps, key=lambda g: abs(g[1]))
        relative = f" ({signed(100 * largest[1] / largest[2], 0)} %)" if largest[2] and attr in ("rt", "ct") else ""
        mean_abs = sum(abs(g[1]) for g in gaps) / len(gaps)
        verdicts = [
            versus_interval(getattr(row.paper, attr), ours_interval(row, attr)) for row in rows if ours_value(row, attr) is not None
        ]
        judged = [v for v in verdicts if v is not None]
        within = f" The paper's value lies within our 95 % interval in {judged.count('within')} of {len(judged)}." if judged else ""
        lines.append(
            f"{name}: ours − paper ranges over [{signed(min(g[1] for g in gaps), digits)}, "
            f"{signed(max(g[1] for g in gaps), digits)}] across {len(gaps)} row(s), mean |Δ| {mean_abs:.{digits}f}; "
            f"largest for {largest[0]}: {signed(largest[1], digits)}{relative}.{within}"
        )
    return lines


def order_agreement(rows: Sequence[Compared], attr: str) -> tuple[int, int] | None:
    """(pairs ordered like the paper, pairs the paper orders strictly) over the rows run; None if < 2."""
    run = [(getattr(r.paper, attr), ours_value(r, attr)) for r in rows if ours_value(r, attr) is not None]
    pairs = agree = 0
    for i in range(len(run)):
        for j in range(i + 1, len(run)):
            (pi, oi), (pj, oj) = run[i], run[j]
            if pi == pj:
                continue
            pairs += 1
            agree += int((pi - pj) * (oi - oj) > 0)  # type: ignore[operator]
    return None if pairs == 0 else (agree, pairs)


def by_method(rows: Sequence[Compared]) -> dict[tuple[str, float | None], Compared]:
    return {(r.paper.key[0], r.paper.key[4]): r for r in rows}


def _reduction_line(name: str, before: Compared, after: Compared) -> str:
    published = cr_reduction(before.paper.cr, after.paper.cr)
    paper_text = f"paper {before.paper.cr:.2f} → {after.paper.cr:.2f} ({pct(published)} fewer collisions)"
    if before.ours is None or after.ours is None:
        missing = [r.paper.label for r in (before, after) if r.ours is None]
        return f"{name}: not computable ({', '.join(missing)} not run); {paper_text}."
    ours = cr_reduction(before.ours.cr, after.ours.cr)
    if ours is None:
        return f"{name}: ours {before.ours.cr:.3f} → {after.ours.cr:.3f}, reduction undefined (no collision without LDM); {paper_text}."
    gap = f"{100 * (ours - published):+.1f} percentage points vs the paper" if published is not None else ""
    return f"{name}: ours {before.ours.cr:.3f} → {after.ours.cr:.3f} ({pct(ours)} fewer collisions); {paper_text}; {gap}."


def _faster_line(name: str, a: Compared, b: Compared) -> str:
    """Whether ``a`` navigates faster (lower RT) than ``b``, ours and the paper's."""
    published = b.paper.rt - a.paper.rt
    paper_text = f"paper: {a.paper.rt:.2f} s vs {b.paper.rt:.2f} s, {'faster' if published > 0 else 'slower'} by {abs(published):.2f} s"
    ours_a, ours_b = ours_value(a, "rt"), ours_value(b, "rt")
    if ours_a is None or ours_b is None:
        why = "not run" if a.ours is None or b.ours is None else "no successful episode"
        return f"{name}: not computable ({why}); {paper_text}."
    diff = ours_b - ours_a
    verdict = "faster" if diff > 0 else "slower" if diff < 0 else "as fast"
    agrees = "as in the paper" if (diff > 0) == (published > 0) else "unlike the paper"
    return f"{name}: ours {ours_a:.2f} s vs {ours_b:.2f} s, {a.paper.label} is {verdict} by {abs(diff):.2f} s ({agrees}); {paper_text}."


def table1_findings(rows: Sequence[Compared]) -> list[str]:
    """The Table I comparison in sentences, computed from ``rows`` (:data:`paper.TABLE_I` order)."""
    by = by_method(rows)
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
        lines.append(f"CT of the ensemble vs one policy: ours {esm.ours.ct / cql.ours.ct:.1f}×, paper {esm.paper.ct / cql.paper.ct:.1f}×.")
    if ldm.ours is not None and ldm.ours.fallback is not None:
        lines.append(f"Att-CQL-LDM handed {pct(ldm.ours.fallback)} of its decisions to the force-based fallback.")
    return lines + metric_gaps(rows)


def table2_findings(rows: Sequence[Compared], att_cql: Compared, force: Compared) -> list[str]:
    """The Table II comparison: the LDM's effect with the GCN encoder, GCN vs attention, LDM vs Force."""
    by = by_method(rows)
    cql = by[("cql", None)]
    lines = [_reduction_line(f"Collision rate GCN-CQL → {r.paper.label}", cql, r) for r in rows if r is not cql]
    # The paper: GCN is the more aggressive encoder (faster, more collisions) than attention.
    if cql.ours is not None and att_cql.ours is not None and cql.ours.rt is not None and att_cql.ours.rt is not None:
        faster = cql.ours.rt < att_cql.ours.rt
        riskier = cql.ours.cr > att_cql.ours.cr
        lines.append(
            f"GCN-CQL vs Att-CQL: ours RT {cql.ours.rt:.2f} vs {att_cql.ours.rt:.2f} s, CR {cql.ours.cr:.3f} vs "
            f"{att_cql.ours.cr:.3f}; GCN is {'faster' if faster else 'not faster'} and {'riskier' if riskier else 'not riskier'} "
            f"(paper: faster and riskier, RT {cql.paper.rt:.2f} vs {att_cql.paper.rt:.2f} s, "
            f"CR {cql.paper.cr:.2f} vs {att_cql.paper.cr:.2f})."
        )
    else:
        lines.append("GCN-CQL vs Att-CQL: not computable (a cell not run or without success).")
    for row in rows:
        if row is not cql:
            lines.append(_faster_line(f"RT, {row.paper.label} vs Force-based", row, force))
    return lines + metric_gaps(rows)
