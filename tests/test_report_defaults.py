"""The report beyond the paper: calibrated detectors, the default LDM's curves, equal-CR comparisons, the ablation."""

from __future__ import annotations

import re

import pytest

from crowdlens.protocol.cells import paper_cells
from crowdlens.report.ablation import DETECTORS, TABLE_I_DEFAULTS, ablation_section, calibrated_thresholds, ours_rows
from crowdlens.report.load import Metrics
from crowdlens.report.tradeoff import equal_cr, tradeoff, tradeoff_table, versus_force

CELLS = paper_cells()


def metrics(cr: float, rt: float | None, fallback: float = 0.2) -> Metrics:
    return Metrics(episodes=500, sr=1 - cr, tr=0.0, cr=cr, rt=rt, ct=1.0, fallback=fallback)


RESULTS = {
    "force_circle4": metrics(0.004, 16.5, 0.0),
    "sarl-cql_circle4": metrics(0.2, 12.5, 0.0),
    "sarl-cql-ldm_circle4_default_k+1.0": metrics(0.0, 15.0),
    "sarl-cql-ldm_circle4_default_k+2.0": metrics(0.03, 13.0),
    "sarl-cql-ldm_circle4_default_cal": metrics(0.02, 13.5),
    "sarl-cql-ldm-filter_circle4_default_cal": metrics(0.04, 12.8, 0.4),
    "sarl-cql-esm-ne_circle4_q0.50": metrics(0.01, 15.5),
    "sarl-cql-esm-ne_circle4_q0.90": metrics(0.05, 14.0),
    "sarl-cql-esm-ne_circle4_cal": metrics(0.03, 14.5),
    "sarl-cql-ldm_circle4_paper_cal": metrics(0.04, 14.9, 0.5),
    "sarl-cql-ldm_circle4_paper_k-0.5": metrics(0.004, 16.5, 1.0),
}


def test_cell_names_keep_every_k_apart():
    names = [c.name for c in CELLS if c.name.startswith("sarl-cql-ldm_circle8_default_k")]
    assert names == [f"sarl-cql-ldm_circle8_default_k{k}" for k in ("+1.0", "+1.25", "+1.5", "+1.75", "+2.0", "+2.5")]


def test_the_curves_sort_every_detector_and_its_calibrated_point():
    t = tradeoff(CELLS, RESULTS, 4, {})
    assert [p.label for p in t.default_gate] == ["k=+1.0", "k=+1.25", "k=+1.5", "k=+1.75", "k=+2.0", "k=+2.5"]
    assert [p.cell for p in t.ldm][2] == "sarl-cql-ldm_circle4_paper_k-0.5"
    assert {p.detector for p in t.calibrated} == {"ldm", "default", "filter", "esm"}
    assert [p.cell for p in t.with_calibrated("default") if p.ours is not None] == [
        "sarl-cql-ldm_circle4_default_k+1.0",
        "sarl-cql-ldm_circle4_default_k+2.0",
        "sarl-cql-ldm_circle4_default_cal",
    ]
    table = tradeoff_table(t)
    assert "| default LDM gate | calibrated |" in table and "| ESM-NE | calibrated |" in table


def test_equal_cr_and_versus_force():
    t = tradeoff(CELLS, RESULTS, 4, {})
    levels = {row["cr_level"]: (row["default"], row["esm"]) for row in equal_cr(t, "default")}
    assert levels == {0.01: (15.0, 15.5), 0.02: (13.5, 15.5), 0.03: (13.0, 14.5), 0.04: (13.0, 14.5), 0.05: (13.0, 14.0)}
    filt = {row["cr_level"]: row["filter"] for row in equal_cr(t, "filter")}
    assert filt[0.03] is None and filt[0.04] == 12.8  # the filter's only point is its calibrated one
    vs = versus_force(t, "default")
    assert vs is not None and vs["cr_level"] == pytest.approx(0.014)
    assert vs["rt"] == 15.0 and vs["faster_s"] == pytest.approx(1.5)  # k=+2.0 collides too often (0.03 > 0.014)


def test_ablation_rows_and_table_i_defaults():
    detector_numbers = {
        "ldm:sarl-ldm": {"8": {"auroc": [0.8, 0.84, 0.82]}},
        "ldm:sarl-ldm-paper": {"8": {"auroc": [0.7, 0.72]}},
        "esm_novelty": {"8": {"auroc": [0.5]}},
    }
    text, numbers = ablation_section(CELLS, RESULTS, detector_numbers)
    assert numbers[DETECTORS[1].label]["auroc_h8"] == pytest.approx(0.82)
    assert numbers[DETECTORS[0].label]["by_humans"]["4"]["rt"] == 14.9
    assert numbers[DETECTORS[3].label]["by_humans"]["6"] is None
    row = next(line for line in text.splitlines() if line.startswith(f"| {DETECTORS[2].label} |"))
    assert "0.820 ± 0.020" in row and "0.960 / 0.040 / 12.80 / 40.0 %" in row and "— (not run)" in row
    assert "4 humans: the default LDM's gate runs in 13.50 s at CR 0.020" in text
    rows = ours_rows(TABLE_I_DEFAULTS, CELLS, RESULTS)
    assert [r.cell for r in rows] == [
        "sarl-cql-ldm_circle4_default_cal",
        "sarl-cql-ldm-filter_circle4_default_cal",
        "sarl-cql-esm-ne_circle4_cal",
    ]


def test_calibrated_thresholds_come_from_each_seeds_manifest():
    cell = next(c for c in CELLS if c.name == "sarl-cql-ldm_circle4_default_cal")
    manifests = {
        f"{cell.name}_s{seed}": {"config": {"method": {"name": "cql-ldm", "delta": delta}}} for seed, delta in ((10, -60.5), (2, -70.25))
    }
    manifests["force_circle4"] = {"config": {"method": {"name": "force"}}}
    assert calibrated_thresholds(manifests, CELLS) == {cell.name: [-70.25, -60.5]}  # in seed order


def test_the_protocol_times_ct_in_exactly_the_cells_whose_tables_show_it(tmp_path):
    from crowdlens.config import EvalConfig, PipelineConfig
    from crowdlens.experiments.pipeline import Pipeline
    from crowdlens.protocol import paper
    from crowdlens.protocol.cells import table_cells
    from crowdlens.report.ablation import GCN_DEFAULT
    from crowdlens.report.load import find_cell

    shown = [row.key for row in (*paper.TABLE_I, *paper.TABLE_II)] + [key for _, key in (*TABLE_I_DEFAULTS, GCN_DEFAULT)]
    shown_cells = {cell.name for cell in (find_cell(CELLS, key) for key in shown) if cell is not None}
    assert shown_cells == {c.name for c in table_cells()}
    timed = set()
    for task in Pipeline(PipelineConfig(), tmp_path).tasks():
        if task.name.startswith("evaluate "):
            samples = task.job.cfg.ct_samples  # type: ignore[attr-defined]
            assert samples in (0, PipelineConfig().eval.ct_samples) and f"--ct-samples {samples}" in task.command
            if samples:
                timed.add(re.sub(r"_s\d+$", "", task.output.name))  # eval/<cell>[_s<seed>]
    # the protocol times some states (> 0), and not EvalConfig's default, so every command names its count
    assert 0 < PipelineConfig().eval.ct_samples != EvalConfig().ct_samples
    assert timed == shown_cells
