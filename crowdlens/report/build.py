"""The Markdown builder: every section of the report, written atomically with its figures and numbers.

:func:`build_report` reads a ``crowdlens reproduce`` run directory::

    <run>/reproduce.json                      commands, configs, code and machine, dataset and model hashes, stage times
    <run>/eval/<cell>[_s<seed>]/episodes.parquet   one directory per evaluated cell and training seed (+ manifest.json, ...)
    <run>/eval/<cell>_s<first seed>/{latents,trajectories}.parquet   Table III material (recorded episodes)
    <run>/models/train_latents.parquet        a sample of the training latents under the first seed's SARL policy
    <run>/detectors/s<seed>/detectors.parquet the detector benchmark of each seed's models

and writes ``<out>/README.md`` (Markdown), the figures as PNG and ``numbers.json`` (the
headline numbers the prose is generated from), all into a temporary sibling directory that
is renamed into place at the end. Anything may be missing: a cell that was not run shows as
"— (not run)", a figure without data is replaced by a sentence saying so.

Which cells to expect comes from the caller (``crowdlens.protocol.cells``). Without it, the
report lays out the cells it finds, and still marks every published row that has no matching
run. The tables and the prose are pure functions of :class:`~crowdlens.report.load.Metrics`
values; only the loaders, the figure writers and :func:`build_report` touch files. No
timestamps enter the output, so the same run directory gives the same report, byte for byte.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from crowdlens.errors import CrowdlensError
from crowdlens.locks import owned_path
from crowdlens.protocol import paper
from crowdlens.protocol.cells import Cell
from crowdlens.provenance import staged_directory, staging_prefix
from crowdlens.report.ablation import (
    GCN_DEFAULT,
    TABLE_I_DEFAULTS,
    ablation_section,
    calibrated_thresholds,
    defaults_findings,
    ours_rows,
    ours_table,
)
from crowdlens.report.detectors import detectors_section
from crowdlens.report.fig3 import FIG3_PNG, SettingResult, fig3_findings, fig3_panels, fig3_results, fig3_speedups, fig3_table
from crowdlens.report.load import Metrics, infer_cells, load_run, novelty_thresholds_of, results_by_cell
from crowdlens.report.markdown import bullets
from crowdlens.report.provenance import cells_section, provenance_section
from crowdlens.report.table3 import table3_section
from crowdlens.report.tables import (
    Compared,
    by_method,
    compare,
    comparison_table,
    cr_reduction,
    ours_value,
    table1_findings,
    table2_findings,
)
from crowdlens.report.tradeoff import (
    FIG4_PNG,
    FIG5_PNG,
    SweepPoint,
    Tradeoff,
    best_rt_below,
    best_rt_below_text,
    beyond_paper_findings,
    equal_cr,
    has_data,
    tradeoff,
    tradeoff_findings,
    tradeoff_panel,
    tradeoff_table,
    tradeoff_verdict,
    versus_force,
)
from crowdlens.viz import plots


def _check_out_dir(final: Path) -> None:
    if final.exists() and (not final.is_dir() or (any(final.iterdir()) and not (final / "README.md").is_file())):
        raise CrowdlensError(f"{final} exists and is not a report directory; choose another --out or remove it")


def _replace_dir(staging: Path, final: Path) -> None:
    """Move the finished ``staging`` directory to ``final``, replacing a previous report."""
    old = None
    if final.exists():
        old = Path(tempfile.mkdtemp(prefix=staging_prefix(final.name), suffix=".old", dir=final.parent))
        os.replace(final, old / final.name)
    os.replace(staging, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _figure(staging: Path, filename: str, alt: str, has_data: bool, draw: Callable[[], Figure], missing: str) -> str:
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
        CrowdlensError: ``out_dir`` exists and is not a report directory, or another run is
            writing it.
    """
    final = Path(out_dir)
    with owned_path(final):  # held from the check to the swap: a second report into this --out is refused at once
        _check_out_dir(final)
        return _build_report_into(final, Path(run_dir), cells=cells, discussion=discussion, tsne_seed=tsne_seed)


def _build_report_into(final: Path, run: Path, *, cells: Sequence[Cell] | None, discussion: str | None, tsne_seed: int) -> Path:
    """:func:`build_report` once ``final`` is held and checked."""
    data = load_run(run)
    thresholds = novelty_thresholds_of(data.reproduce)
    layout: list[Cell] = list(cells) if cells is not None else list(infer_cells(data.summary, thresholds))
    results = results_by_cell(data.summary, data.per_seed)

    with staged_directory(final) as staging:
        table1 = compare(paper.TABLE_I, layout, results)
        table2 = compare(paper.TABLE_II, layout, results)
        settings = fig3_results(layout, results)
        curves = {h: tradeoff(layout, results, h, thresholds) for h in (4, 6, 8)}
        t1 = table1_findings(table1)
        att_cql, force4 = table1[0], table1[3]
        chosen = calibrated_thresholds(data.manifests, layout)
        defaults = ours_rows(TABLE_I_DEFAULTS, layout, results)
        gcn_default = ours_rows([GCN_DEFAULT], layout, results)
        t1_defaults = defaults_findings(defaults, att_cql.ours, force4.ours)

        fig3 = _figure(
            staging,
            FIG3_PNG,
            "Fig. 3",
            any(s.ours is not None for s in settings),
            lambda: plots.outcome_figure(fig3_panels(settings)),
            "No Fig. 3 cell was run: figure not drawn.",
        )
        fig4 = _figure(
            staging,
            FIG4_PNG,
            "Fig. 4",
            has_data(curves[4]),
            lambda: plots.tradeoff_figure([tradeoff_panel(curves[4])]),
            "No 4-human circle cell with a successful episode: figure not drawn.",
        )
        fig5 = _figure(
            staging,
            FIG5_PNG,
            "Fig. 5",
            has_data(curves[6]) or has_data(curves[8]),
            lambda: plots.tradeoff_figure([tradeoff_panel(curves[6]), tradeoff_panel(curves[8])]),
            "No 6- or 8-human circle cell with a successful episode: figure not drawn.",
        )
        table3, table3_numbers = table3_section(run, layout, staging, tsne_seed)
        detectors, detector_numbers = detectors_section(run, staging)
        ablation, ablation_numbers = ablation_section(layout, results, detector_numbers)

        numbers = {
            **_numbers(table1, table2, settings, curves, table3_numbers),
            "detectors": detector_numbers,
            "ablation": ablation_numbers,
            "table1_defaults": {
                r.label: {"cell": r.cell, "ours": _metrics_dict(r.ours), "thresholds": chosen.get(r.cell or "")} for r in defaults
            },
            "table2_default": {
                r.label: {"cell": r.cell, "ours": _metrics_dict(r.ours), "thresholds": chosen.get(r.cell or "")} for r in gcn_default
            },
            "tradeoff_defaults": {
                str(h): {d: {"equal_cr": equal_cr(t, d), "versus_force": versus_force(t, d)} for d in ("default", "filter")}
                for h, t in curves.items()
            },
        }
        ran = sum(c.name in results for c in layout)
        headline = [
            t1[0],
            t1[1],
            *t1_defaults[:1],
            *(
                f"Figs. 4–5, {h} humans — best RT at CR < {100 * paper.TRADEOFF_CR_LEVEL:g} %: LDM "
                f"{best_rt_below_text(curves[h].ldm, paper.TRADEOFF_CR_LEVEL)}, ensemble "
                f"{best_rt_below_text(curves[h].esm, paper.TRADEOFF_CR_LEVEL)}."
                for h in (4, 6, 8)
            ),
        ]
        intro = (
            f"Reproduction of *Risk-Sensitive Mobile Robot Navigation in Crowded Environment via Offline Reinforcement "
            f"Learning* (§V) from the run directory `{run.name}`: {ran} of {len(layout)} cells evaluated. Our numbers "
            f"are set beside the paper's; every sentence below is computed from the tables. Cells read "
            f'"ours [95 % interval] / paper (ours − paper, within|outside)": *within* when the paper\'s number lies in our '
            f"interval (Wilson for the rates, a seeded bootstrap for RT; CT has none), so the difference may be sampling "
            f"noise; rates are fractions of episodes, RT is the mean navigation time of the successful episodes, CT the "
            f"mean time per decision."
        )
        body: list[tuple[str, str, str]] = [  # (anchor, heading, Markdown)
            ("summary", "Summary", bullets(headline)),
            (
                "table-i",
                "Table I: 4-human circle crossing",
                "The paper's rows at the paper's setting: its LDM (the max backup of eq. 11) at δ = m − 0.5σ.\n\n"
                + comparison_table(table1)
                + "\n\n"
                + bullets(t1)
                + "\n\n### Beyond the paper: the default detectors\n\nThe default LDM (data backup) as a gate and as an "
                "action filter, and ESM-NE, each at the threshold calibrated for its training seed's models (CR at most the "
                "target on calibration episodes; the thresholds per seed are listed). No published counterpart.\n\n"
                + ours_table(defaults, chosen)
                + "\n\n"
                + bullets(t1_defaults),
            ),
            (
                "table-ii",
                "Table II: GCN encoder",
                "4-human circle crossing.\n\n"
                + comparison_table(table2)
                + "\n\n"
                + bullets(table2_findings(table2, att_cql, force4))
                + "\n\nBeyond the paper, the default LDM with the GCN encoder at its calibrated threshold:\n\n"
                + ours_table(gcn_default, chosen),
            ),
            (
                "fig-3",
                "Fig. 3: nine settings",
                "Att-CQL, Att-CQL-LDM and the force-based policy in circle crossing, street crossing and circle crossing "
                "with static humans, with 4, 6 and 8 humans. Our Att-CQL-LDM is the default detector at its calibrated "
                "threshold (chosen once, on 4-human circle crossing); the paper's is its LDM at δ = m − 0.5σ. Green: "
                "success, yellow: timeout, red: collision; RT above the bars. The paper shows these bars only as a figure; "
                "the two numbers its text states are compared below.\n\n"
                + fig3
                + "\n\n"
                + bullets(fig3_findings(settings))
                + "\n\n"
                + fig3_table(settings),
            ),
            (
                "fig-4",
                "Fig. 4: safety–efficiency, 4 humans",
                f"CR against RT over the detectors' thresholds (paper: {paper.TRADEOFF_RANGES[4]}). Filled markers: "
                "ours; hollow: the paper's; stars: each detector at its calibrated threshold. Beyond the paper: the default "
                "LDM's gate and filter over k.\n\n"
                + fig4
                + "\n\n"
                + bullets(tradeoff_findings(curves[4]))
                + "\n\n**Beyond the paper.**\n\n"
                + bullets(beyond_paper_findings(curves[4]))
                + "\n\n"
                + tradeoff_table(curves[4]),
            ),
            (
                "fig-5",
                "Fig. 5: safety–efficiency, 6 and 8 humans",
                f"Paper: {paper.TRADEOFF_RANGES[6]}. Filled markers: ours; hollow: the paper's.\n\n"
                + fig5
                + "".join(
                    f"\n\n### {h} humans\n\n"
                    + bullets(tradeoff_findings(curves[h]))
                    + "\n\n**Beyond the paper.**\n\n"
                    + bullets(beyond_paper_findings(curves[h]))
                    + "\n\n"
                    + tradeoff_table(curves[h])
                    for h in (6, 8)
                ),
            ),
            ("table-iii", "Table III: one collision of Att-CQL, with and without LDM", table3),
            ("detectors", "Detectors: ranking risk before any threshold", detectors),
            ("ablation", "Ablation: which LDM, which run-time use", ablation),
            (
                "discussion",
                "Discussion",
                discussion.strip() if discussion else "_Not written yet: pass `discussion=` to `build_report`._",
            ),
            ("provenance", "Provenance", provenance_section(data.reproduce, data.reproduce_error)),
            ("cells", "Cells", cells_section(layout, results, data.manifests)),
        ]
        contents = bullets([f"[{heading}](#{anchor})" for anchor, heading, _ in body])
        sections = ["# crowdlens reproduction report", intro, "## Contents\n\n" + contents]
        sections += [f'<a id="{anchor}"></a>\n\n## {heading}\n\n{text}' for anchor, heading, text in body]
        (staging / "README.md").write_text("\n\n".join(sections) + "\n", encoding="utf-8")
        (staging / "numbers.json").write_text(json.dumps(numbers, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        _replace_dir(staging, final)
    return final / "README.md"


def _metrics_dict(m: Metrics | None) -> dict[str, Any] | None:
    if m is None:
        return None
    intervals = {f"{attr}_ci": list(ci) if (ci := m.interval(attr)) else None for attr in ("sr", "tr", "cr", "rt")}
    spread = {f"{attr}_std": m.std(attr) for attr in ("sr", "tr", "cr", "rt")}
    return {
        "episodes": m.episodes,
        "seeds": m.seeds,
        "sr": m.sr,
        "tr": m.tr,
        "cr": m.cr,
        "rt": m.rt,
        "ct": m.ct,
        "fallback": m.fallback,
        **intervals,
        **spread,
    }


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
    by1 = by_method(table1)
    cql, ldm = by1[("cql", None)], by1[("cql-ldm", -0.5)]
    level = paper.TRADEOFF_CR_LEVEL
    return {
        "table1": {r.paper.label: {"cell": r.cell, "ours": _metrics_dict(r.ours)} for r in table1},
        "table2": {r.paper.label: {"cell": r.cell, "ours": _metrics_dict(r.ours)} for r in table2},
        "table1_cr_reduction": {
            "ours": cr_reduction(ours_value(cql, "cr"), ours_value(ldm, "cr")),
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
                "verdict": tradeoff_verdict(t, level),
            }
            for h, t in curves.items()
        },
        "table3": dict(table3),
    }
