"""``crowdlens summary``: one row per evaluation run directory, never two runs merged.

Every ``episodes.parquet`` under the directories is one run; its row is keyed by the run's path
relative to the directory (``run_id``: ``sweepA/force_circle4``, or the cell name for a
directory of cells), or to the directories' common parent when several are given
(``a/force_circle4`` and ``b/force_circle4`` for ``runs/a runs/b``), so two sweeps that share
cell names stay two rows each.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import polars as pl

from crowdlens.eval.metrics import scan_runs, summarize


def summary_by_run(directories: str | Path | Sequence[str | Path]) -> tuple[pl.DataFrame, list[str]]:
    """The summary table of every run under ``directories`` and notes on what it kept apart.

    Args:
        directories: one directory (or episodes.parquet), or several.

    Returns:
        The :func:`~crowdlens.eval.metrics.summarize` table with ``run_id`` the run's relative
        path, and one note per cell name that several runs share.

    Raises:
        CrowdlensError: no episodes.parquet under one of ``directories``, or an unreadable one.
    """
    roots = [Path(directories)] if isinstance(directories, str | Path) else [Path(d) for d in directories]
    if len(roots) == 1:
        base = roots[0].parent if roots[0].is_file() else roots[0]
        where = str(roots[0])
    else:
        # Absolute, so that the scanned paths and their common parent are spelled alike.
        roots = [root.absolute() for root in roots]
        base = Path(os.path.commonpath([root.parent if root.is_file() else root for root in roots]))
        where = "the given directories"
    frame = scan_runs(roots).with_columns(
        run_id=pl.col("source_file").map_elements(lambda path: _relative_run(Path(path), base), return_dtype=pl.String)
    )
    table = summarize(frame).sort("run_id")
    names = Counter(Path(run).name for run in table["run_id"].to_list())
    notes = [
        f"{count} runs of cell {name} under {where} kept apart: "
        + ", ".join(run for run in table["run_id"].to_list() if Path(run).name == name)
        for name, count in sorted(names.items())
        if count > 1
    ]
    return table, notes


def _relative_run(episodes_file: Path, base: Path) -> str:
    run = episodes_file.parent
    try:
        relative = run.relative_to(base)
    except ValueError:
        return run.name
    return relative.as_posix() if relative.parts else run.name
