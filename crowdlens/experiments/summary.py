"""``crowdlens summary``: one row per evaluation run directory, never two runs merged.

Every ``episodes.parquet`` under the directory is one run; its row is keyed by the run's path
relative to the directory (``run_id``: ``sweepA/force_circle4``, or the cell name for a
directory of cells), so two sweeps that share cell names stay two rows each.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import polars as pl

from crowdlens.eval.metrics import scan_runs, summarize


def summary_by_run(directory: str | Path) -> tuple[pl.DataFrame, list[str]]:
    """The summary table of every run under ``directory`` and notes on what it kept apart.

    Returns:
        The :func:`~crowdlens.eval.metrics.summarize` table with ``run_id`` the run's relative
        path, and one note per cell name that several runs under ``directory`` share.

    Raises:
        CrowdlensError: no episodes.parquet under ``directory``, or an unreadable one.
    """
    root = Path(directory)
    base = root.parent if root.is_file() else root
    frame = scan_runs(root).with_columns(
        run_id=pl.col("source_file").map_elements(lambda path: _relative_run(Path(path), base), return_dtype=pl.String)
    )
    table = summarize(frame).sort("run_id")
    names = Counter(Path(run).name for run in table["run_id"].to_list())
    notes = [
        f"{count} runs of cell {name} under {root} kept apart: "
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
