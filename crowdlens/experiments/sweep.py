"""``crowdlens sweep``: a grid of evaluation runs, one directory per cell, resumable.

A cell's directory appears only when the cell is complete (``evaluate`` renames a staging
directory into place), so a rerun skips finished cells and redoes an interrupted one after
removing its leftover staging directory.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from crowdlens.config import SimConfig
from crowdlens.experiments.evaluate import Checkpoints, EvalConfig, evaluate


@dataclass(frozen=True, slots=True)
class SweepCell:
    """One grid point: its directory name and its evaluation config."""

    name: str
    cfg: EvalConfig
    k_given: bool


def cell_name(method: str, scenario: str, humans: int, *, k: float | None = None, novelty: float | None = None) -> str:
    """``<method>_<scenario><humans>[_k<k>][_n<threshold>]``, e.g. ``cql-ldm_circle4_k-0.5``."""
    name = f"{method}_{scenario}{humans}"
    if k is not None:
        name += f"_k{k:+.2f}"
    if novelty is not None:
        name += f"_n{novelty:.4g}"
    return name


def grid(
    base: EvalConfig,
    *,
    methods: Sequence[str],
    scenarios: Sequence[str],
    humans: Sequence[int],
    ks: Sequence[float] = (),
    novelties: Sequence[float] = (),
) -> list[SweepCell]:
    """Every (method, scenario, humans) cell; ``cql-ldm`` once per k, ``cql-esm-ne`` once per threshold."""
    cells = []
    for scenario in scenarios:
        for n in humans:
            sim: SimConfig = dataclasses.replace(base.sim, scenario=scenario, n_humans=n)
            for method in methods:
                variants: list[tuple[float | None, float | None]] = [(None, None)]
                if method == "cql-ldm":
                    variants = [(k, None) for k in ks] or [(None, None)]
                elif method == "cql-esm-ne":
                    variants = [(None, t) for t in novelties]
                for k, novelty in variants:
                    cfg = dataclasses.replace(
                        base, method=method, sim=sim, k=base.k if k is None else k, novelty_threshold=novelty
                    )
                    cells.append(SweepCell(cell_name(method, scenario, n, k=k, novelty=novelty), cfg, k is not None))
    return cells


def remove_interrupted(out_dir: Path) -> list[Path]:
    """Delete staging directories left by interrupted cells; returns what was removed."""
    leftovers = sorted(p for p in out_dir.glob(".*.part") if p.is_dir())
    for path in leftovers:
        shutil.rmtree(path)
    return leftovers


def run_sweep(
    cells: Sequence[SweepCell],
    paths: Checkpoints,
    out_dir: str | Path,
    *,
    on_cell: Callable[[SweepCell, bool], None] | None = None,
) -> list[Path]:
    """Evaluate every cell not already finished under ``out_dir``; returns the cell directories.

    ``on_cell(cell, skipped)`` is called after each cell.
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    remove_interrupted(root)
    done = []
    for cell in cells:
        target = root / cell.name
        skipped = target.exists()
        if not skipped:
            needs = Checkpoints(
                policy=paths.policy if cell.cfg.method in ("cql", "cql-ldm") else None,
                ldm=paths.ldm if cell.cfg.method == "cql-ldm" else None,
                ensemble=paths.ensemble if cell.cfg.method in ("cql-esm", "cql-esm-ne") else None,
            )
            evaluate(cell.cfg, needs, target, k_given=cell.k_given)
        done.append(target)
        if on_cell is not None:
            on_cell(cell, skipped)
    return done
