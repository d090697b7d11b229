"""Beyond the paper: the default detectors at their calibrated thresholds, and the LDM ablation.

Every calibrated cell runs at the threshold ``crowdlens calibrate`` chose for its training
seed's models on calibration episodes (4-human circle crossing, seeds disjoint from the data
and test seeds); the same threshold is used at 6 and 8 humans. Two tables come from them:

* Table I beyond the paper: the default LDM (gate and filter) and ESM-NE at 4 humans;
* the ablation: the paper's LDM and the default one, gate and filter, and ESM-NE, with the
  detector benchmark's AUROC (H = 8 steps) beside SR, CR, RT and fallback share at 4, 6 and 8
  humans.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from crowdlens.protocol.cells import HUMAN_COUNTS, Cell, Key, LDMVariant
from crowdlens.report.load import Metrics, find_cell, manifests_of
from crowdlens.report.markdown import DASH, NOT_RUN, bullets, md_table, num, pct, with_interval

ABLATION_HORIZON = "8"
"""The detector benchmark's horizon shown in the ablation (steps; 2 s)."""


@dataclass(frozen=True, slots=True)
class Detector:
    """One calibrated detector of the ablation."""

    label: str
    method: str
    ldm: LDMVariant | None
    score: str
    """Its column in the detector benchmark (``ldm:<model dir>``, ``esm_novelty``)."""

    def key(self, humans: int, encoder: str = "sarl") -> Key:
        return (self.method, encoder, "circle", humans, None, self.ldm, True)


DETECTORS: tuple[Detector, ...] = (
    Detector("paper's LDM (max backup), gate", "cql-ldm", "paper", "ldm:sarl-ldm-paper"),
    Detector("default LDM (data backup), gate", "cql-ldm", "default", "ldm:sarl-ldm"),
    Detector("default LDM (data backup), filter", "cql-ldm-filter", "default", "ldm:sarl-ldm"),
    Detector("ensemble novelty (ESM-NE), gate", "cql-esm-ne", None, "esm_novelty"),
)
"""The ablation's rows, the paper's LDM first."""

TABLE_I_DEFAULTS: tuple[tuple[str, Key], ...] = (
    ("Att-CQL-LDM (default)", DETECTORS[1].key(4)),
    ("Att-CQL-LDM-filter (default)", DETECTORS[2].key(4)),
    ("Att-CQL-ESM-NE (calibrated)", DETECTORS[3].key(4)),
)
"""Table I's rows beyond the paper: the calibrated default detectors at 4 humans."""

GCN_DEFAULT: tuple[str, Key] = ("GCN-CQL-LDM (default)", DETECTORS[1].key(4, "gcn"))


@dataclass(frozen=True, slots=True)
class OursRow:
    label: str
    cell: str | None
    ours: Metrics | None


def ours_rows(rows: Sequence[tuple[str, Key]], cells: Sequence[Cell], results: Mapping[str, Metrics]) -> list[OursRow]:
    out = []
    for label, key in rows:
        cell = find_cell(cells, key)
        out.append(OursRow(label, cell.name if cell else None, results.get(cell.name) if cell else None))
    return out


def ours_table(rows: Sequence[OursRow], thresholds: Mapping[str, list[float]]) -> str:
    """Rows without a published counterpart: ours with intervals and the seeds' calibrated thresholds."""
    body = []
    for row in rows:
        m = row.ours
        chosen = thresholds.get(row.cell or "", [])
        threshold = ", ".join(f"{v:.4g}" for v in chosen) if chosen else DASH
        if m is None:
            body.append([row.label, *([DASH] * 6), threshold, NOT_RUN])
            continue
        body.append(
            [
                row.label,
                with_interval(m.sr, m.sr_ci, 3, m.std("sr")),
                with_interval(m.tr, m.tr_ci, 3, m.std("tr")),
                with_interval(m.cr, m.cr_ci, 3, m.std("cr")),
                with_interval(m.rt, m.rt_ci, 2, m.std("rt")),
                num(m.ct, 2),
                pct(m.fallback),
                threshold,
                str(m.episodes),
            ]
        )
    headers = ["method", "SR ↑", "TR ↓", "CR ↓", "RT [s] ↓", "CT [ms] ↓", "fallback share", "threshold per seed", "episodes"]
    return md_table(headers, body, numeric=[False] + [True] * 6 + [False, True])


def calibrated_thresholds(manifests: Mapping[str, Mapping[str, Any]], cells: Sequence[Cell]) -> dict[str, list[float]]:
    """Cell name → the threshold each training seed's calibration chose (seed order), from the evaluations' manifests."""
    out: dict[str, list[float]] = {}
    for cell in cells:
        if not cell.calibrated:
            continue
        values = []
        for manifest in manifests_of(manifests, cell.name):
            method = manifest.get("config", {}).get("method", {})
            value = method.get("delta", method.get("novelty_threshold")) if isinstance(method, Mapping) else None
            if isinstance(value, int | float):
                values.append(float(value))
        if values:
            out[cell.name] = values
    return out


def _auroc(detector_numbers: Mapping[str, Any], score: str, horizon: str = ABLATION_HORIZON) -> tuple[float, float] | None:
    values = detector_numbers.get(score, {}).get(horizon, {}).get("auroc", [])
    finite = [v for v in values if np.isfinite(v)]
    if not finite:
        return None
    return float(np.mean(finite)), float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0


def ablation_section(
    cells: Sequence[Cell], results: Mapping[str, Metrics], detector_numbers: Mapping[str, Any]
) -> tuple[str, dict[str, Any]]:
    """The ablation table (detector × AUROC and SR / CR / RT / fallback share at 4, 6, 8 humans), its findings and numbers."""
    headers = ["detector", f"AUROC (H = {ABLATION_HORIZON})"] + [f"{h} humans: SR / CR / RT [s] / fallback" for h in HUMAN_COUNTS]
    body: list[list[str]] = []
    numbers: dict[str, dict[str, Any]] = {}
    for detector in DETECTORS:
        auroc = _auroc(detector_numbers, detector.score)
        row = [detector.label, DASH if auroc is None else f"{auroc[0]:.3f} ± {auroc[1]:.3f}"]
        per_crowd: dict[str, Any] = {}
        for humans in HUMAN_COUNTS:
            cell = find_cell(cells, detector.key(humans))
            m = results.get(cell.name) if cell else None
            row.append(NOT_RUN if m is None else f"{m.sr:.3f} / {m.cr:.3f} / {num(m.rt, 2)} / {pct(m.fallback)}")
            per_crowd[str(humans)] = (
                None if m is None else {"cell": cell.name if cell else None, "sr": m.sr, "cr": m.cr, "rt": m.rt, "fallback": m.fallback}
            )
        body.append(row)
        numbers[detector.label] = {"auroc_h8": None if auroc is None else auroc[0], "by_humans": per_crowd}
    table = md_table(headers, body, numeric=[False, True, True, True, True])
    findings = []
    paper_gate, default_gate = numbers[DETECTORS[0].label], numbers[DETECTORS[1].label]
    for crowd in (str(h) for h in HUMAN_COUNTS):
        a, b = paper_gate["by_humans"].get(crowd), default_gate["by_humans"].get(crowd)
        if a is not None and b is not None and a["rt"] is not None and b["rt"] is not None:
            findings.append(
                f"{crowd} humans: the default LDM's gate runs in {b['rt']:.2f} s at CR {b['cr']:.3f} "
                f"(fallback {pct(b['fallback'])}); the paper's LDM at the same target in {a['rt']:.2f} s at CR {a['cr']:.3f} "
                f"(fallback {pct(a['fallback'])})."
            )
    text = (
        "Every row runs at the threshold calibrated for its training seed's models (collision rate at most the target on "
        "calibration episodes of 4-human circle crossing, seeds from 200000), kept unchanged at 6 and 8 humans; values are "
        "means over the training seeds. AUROC: the detector benchmark's, mean ± std over the seeds (the filter uses the same "
        "score as the gate). The full variant study (γ, β, conditional energy, proximity terms) is in "
        "`reports/calibration/ldm_variants.md`.\n\n" + table + ("\n\n" + bullets(findings) if findings else "")
    )
    return text, numbers


def defaults_findings(rows: Sequence[OursRow], cql: Metrics | None, force: Metrics | None) -> list[str]:
    """Each default detector against vanilla Att-CQL (collisions avoided) and Force (time saved)."""
    lines = []
    for row in rows:
        m = row.ours
        if m is None:
            lines.append(f"{row.label}: not run.")
            continue
        parts = []
        if cql is not None and cql.cr > 0:
            parts.append(f"CR {cql.cr:.3f} → {m.cr:.3f} against Att-CQL ({pct((cql.cr - m.cr) / cql.cr)} fewer collisions)")
        if force is not None and force.rt is not None and m.rt is not None:
            gain = force.rt - m.rt
            verdict = f"faster by {gain:.2f} s" if gain >= 0 else f"slower by {-gain:.2f} s"
            parts.append(f"RT {m.rt:.2f} s against Force's {force.rt:.2f} s ({verdict}; Force's CR {force.cr:.3f})")
        parts.append(f"the fallback takes {pct(m.fallback)} of the decisions")
        lines.append(f"{row.label}: " + "; ".join(parts) + ".")
    return lines
