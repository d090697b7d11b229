"""``crowdlens sweep``: a grid of evaluation runs, one directory per cell, resumable.

A cell's directory appears only when the cell is complete (``evaluate`` renames a staging
directory into place), so a rerun skips finished cells and redoes an interrupted one after
removing its leftover staging directory. A finished cell is reused only when its manifest
names the same configuration (config hash) and the same checkpoints (sha256) as the cell
requested; a sweep rerun with other episodes, seeds, thresholds or models refuses before any
work, naming the cells that differ, or recomputes them with ``overwrite``.

The cells run in worker processes or as Ray tasks (one torch thread each,
``crowdlens.experiments.tasks``); a cell's tables and recordings do not depend on the backend,
the number of workers or the order. The
directory is held by one sweep at a time (``crowdlens.locks``); ``sweep.json``
records the run id of every sweep that wrote into it, the grid's config hash and its cells.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import shutil
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdlens import __version__
from crowdlens.config import SCENARIOS, SWEEP_LOCAL_WORKERS, Backend, EvalConfig, config_hash, is_scenario
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQLESMNE, CQLLDM, ROLES, CheckpointPaths, MethodSpec, method_spec
from crowdlens.experiments.evaluate import EvaluateJob, check_calibration_overlap, check_trained_on, run_config
from crowdlens.experiments.tasks import Task, TaskEvent, run_tasks
from crowdlens.locks import owned_directory
from crowdlens.provenance import atomic_write_bytes, bytes_sha256, file_sha256, remove_stale_staging
from crowdlens.train.header import read_description

logger = logging.getLogger(__name__)

SWEEP_RECORD = "sweep.json"


@dataclass(frozen=True, slots=True)
class SweepCell:
    """One grid point: its directory name, the method and the evaluation config."""

    name: str
    method: MethodSpec
    cfg: EvalConfig
    calibration: Path | None = None
    """The ``crowdlens calibrate`` file the method's threshold comes from."""


def cell_name(method: MethodSpec, scenario: str, humans: int) -> str:
    """``<method>_<scenario><humans>[_k<k>][_n<threshold>|_q<quantile>]``, e.g. ``cql-ldm_circle4_k-0.50``."""
    name = f"{method.name}_{scenario}{humans}"
    if isinstance(method, CQLLDM):
        name += f"_k{method.k:+.2f}" if method.delta is None else f"_d{method.delta:.4g}"
    if isinstance(method, CQLESMNE):
        name += f"_n{method.novelty_threshold:.4g}" if method.novelty_threshold is not None else f"_q{method.novelty_quantile:.2f}"
    return name


def method_grid(methods: Sequence[str], params: Mapping[str, Sequence[Any]], option_names: Mapping[str, str]) -> list[MethodSpec]:
    """Every method with every combination of the swept values of its own parameters.

    Args:
        methods: method names.
        params: parameter name → values; a method takes the lists of the parameters it has
            (``k`` for ``cql-ldm``, ``novelty_threshold`` for ``cql-esm-ne``) and its defaults
            for the rest.
        option_names: parameter name → CLI option, for messages.
    """
    specs: list[MethodSpec] = []
    for name in methods:
        base = method_spec(name)
        own = {key: values for key, values in params.items() if values and key in {f.name for f in dataclasses.fields(base)}}  # type: ignore[arg-type]
        combos: list[dict[str, Any]] = [{}]
        for key, values in own.items():
            combos = [{**combo, key: value} for combo in combos for value in values]
        specs += [method_spec(name, combo, option_names=option_names) for combo in combos]
    return specs


def grid(
    base: EvalConfig,
    *,
    methods: Sequence[MethodSpec],
    scenarios: Sequence[str],
    humans: Sequence[int],
    calibrations: Mapping[MethodSpec, Path] | None = None,
) -> list[SweepCell]:
    """Every (method, scenario, humans) cell, scenario-major.

    ``calibrations`` names the calibration file of the methods whose threshold came from one.

    Raises:
        ValueError: an unknown scenario.
    """
    cells = []
    for scenario in scenarios:
        if not is_scenario(scenario):
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
        for n in humans:
            cfg = dataclasses.replace(base, sim=dataclasses.replace(base.sim, scenario=scenario, n_humans=n))
            cells += [SweepCell(cell_name(method, scenario, n), method, cfg, (calibrations or {}).get(method)) for method in methods]
    return cells


def estimated_cost(cell: SweepCell) -> float:
    """A cell's evaluation time up to a constant: episodes × the method's relative cost × a power
    of the agents (a 500-episode cell's time grows about as (N + 1)^1.2 from 4 to 8 humans: longer
    episodes of more agents; measured with benchmarks/sweep.py's grids)."""
    return cell.cfg.episodes * cell.method.relative_cost * math.pow(cell.cfg.sim.n_humans + 1, 1.2)


def needed_paths(method: MethodSpec, paths: CheckpointPaths) -> CheckpointPaths:
    """The given checkpoints the method needs (a sweep passes every model to every cell)."""
    return CheckpointPaths(**{role: getattr(paths, role) if role in method.needs else None for role in ROLES})


def check_training_overlap(cells: Sequence[SweepCell], paths: CheckpointPaths) -> None:
    """Refuse test seeds a given model was trained on, before any cell runs.

    Each cell checks again when it loads its models; this reads only the checkpoints' headers, so
    the driver does not import torch for it. A checkpoint it cannot read is left to the cells that
    load it, whose errors say what is wrong.
    """
    for role in ROLES:
        path = getattr(paths, role)
        found = read_description(path, role) if path is not None else None
        if found is None:
            continue
        file, description = found
        for seed, episodes in sorted({(c.cfg.seed, c.cfg.episodes) for c in cells if role in c.method.needs}):
            check_trained_on(seed, episodes, file.name, description)


def stale_reason(cell: SweepCell, checkpoints: Mapping[str, tuple[str, str]], directory: Path) -> str | None:
    """Why the finished cell in ``directory`` is not ``cell`` with ``checkpoints`` (None: it is).

    Args:
        checkpoints: role → (file name, sha256) of every checkpoint the sweep was given.
    """
    try:
        manifest = json.loads((directory / "manifest.json").read_text())
    except (OSError, ValueError):
        return "no readable manifest.json"
    if not isinstance(manifest, dict):
        return "no readable manifest.json"
    if manifest.get("config_hash") != config_hash(run_config(cell.method, cell.cfg)):
        return "another configuration (episodes, seed, environment or method parameters)"
    wanted = dict(checkpoints[role] for role in cell.method.needs if role in checkpoints)
    if cell.calibration is not None:
        wanted[cell.calibration.name] = file_sha256(cell.calibration)
    if manifest.get("inputs", {}) != wanted:
        return "other checkpoints"
    return None


def run_sweep(
    cells: Sequence[SweepCell],
    paths: CheckpointPaths,
    out_dir: str | Path,
    *,
    overwrite: bool = False,
    backend: Backend | None = None,
    on_cell: Callable[[SweepCell, bool], None] | None = None,
) -> list[Path]:
    """Evaluate every cell not already finished under ``out_dir``; returns the cell directories.

    Args:
        cells: the grid.
        paths: every checkpoint given (each cell takes those its method needs).
        out_dir: the sweep directory (one subdirectory per cell).
        overwrite: recompute finished cells made with another configuration or checkpoints.
        backend: where the cells run (default ``Backend()``: this process, one cell at a time;
            ``workers`` > 1: that many worker processes; ``ray``: Ray tasks).
        on_cell: called after each cell with ``skipped`` (it was already done).

    Raises:
        CrowdlensError: two cells of one name (a value given twice), a cell's test seeds overlap a
            model's training episodes or its calibration episodes, another run holds ``out_dir``,
            Ray is missing or unreachable, or a finished cell was made with another configuration
            or other checkpoints (checked for every cell before any work) and ``overwrite`` is False.
    """
    root = Path(out_dir)
    backend = backend or Backend()
    repeated = [name for name, count in collections.Counter(c.name for c in cells).items() if count > 1]
    if repeated:
        raise CrowdlensError(
            f"the grid has cell {repeated[0]} more than once: give each value of --methods, --scenarios, --humans "
            "and the threshold lists once"
        )
    # Before any cell runs: the models' training episodes, then each calibration file's, once per
    # file and seed range (the cells of one file share them).
    check_training_overlap(cells, paths)
    for path, seed, episodes in sorted({(c.calibration, c.cfg.seed, c.cfg.episodes) for c in cells if c.calibration is not None}):
        check_calibration_overlap(seed, episodes, path)
    with owned_directory(root):
        finished = [cell for cell in cells if (root / cell.name).exists()]
        # Each given checkpoint is hashed once, not once per finished cell.
        checkpoints: dict[str, tuple[str, str]] = {
            r: (p.name, file_sha256(p)) for r in ROLES if finished and (p := getattr(paths, r)) is not None
        }
        stale = {}
        for cell in finished:
            if (reason := stale_reason(cell, checkpoints, root / cell.name)) is not None:
                stale[cell.name] = reason
        if stale and not overwrite:
            first, reason = next(iter(stale.items()))
            more = f" and {len(stale) - 1} more" if len(stale) > 1 else ""
            raise CrowdlensError(
                f"{root} holds cell {first}{more} made with {reason}; choose another --out, or pass --overwrite to recompute them"
            )
        remove_stale_staging(root)  # what killed cells left (a live run's staging is kept)
        for name in stale:
            shutil.rmtree(root / name)
        _record_run(root, cells)
        by_name = {cell.name: cell for cell in cells}
        tasks = [
            Task(
                f"evaluate {cell.name}",
                root / cell.name,
                "",
                EvaluateJob(cell.method, cell.cfg, needed_paths(cell.method, paths), root / cell.name, cell.calibration),
            )
            # Longest first, so the last cells to start are short and the workers finish together;
            # results do not depend on the order.
            for cell in sorted(cells, key=estimated_cost, reverse=True)
        ]

        def report(event: TaskEvent) -> None:
            if on_cell is not None and event.kind in ("skipped", "finished"):
                on_cell(by_name[event.task.name.removeprefix("evaluate ")], event.kind == "skipped")

        local = backend.kind == "local"
        workers = backend.workers or (SWEEP_LOCAL_WORKERS if local else None)
        run_tasks(
            tasks,
            workers=workers,
            on_event=report,
            in_process=local and workers == 1,
            # Cells take seconds: a fresh worker's start-up is not worth paying more than once.
            short_tasks=True,
            backend=backend.kind,
            address=backend.address,
        )
    return [root / cell.name for cell in cells]


def _logged_runs(record_path: Path) -> list[Any]:
    """The runs ``sweep.json`` lists; a file that is not a sweep log is kept aside as ``sweep.json.unreadable``.

    Nothing in crowdlens reads the log back, so an unreadable one does not stop the sweep; it is
    moved rather than overwritten because its earlier entries (or a user's file) may be wanted.
    """
    if not record_path.exists():
        return []
    try:
        runs = json.loads(record_path.read_text()).get("runs")
    except (OSError, ValueError, AttributeError):
        runs = None
    if isinstance(runs, list):
        return runs
    kept = record_path.with_name(record_path.name + ".unreadable")
    os.replace(record_path, kept)
    logger.warning("%s is not a crowdlens sweep log; it is kept as %s and a new log is started", record_path, kept)
    return []


def _record_run(root: Path, cells: Sequence[SweepCell]) -> None:
    """Append this sweep's run id, grid hash and cells to ``sweep.json`` (one entry per sweep run)."""
    record_path = root / SWEEP_RECORD
    runs = _logged_runs(record_path)
    grid = [{"cell": cell.name, "config_hash": config_hash(run_config(cell.method, cell.cfg))} for cell in cells]
    grid_hash = bytes_sha256(json.dumps(grid, sort_keys=True).encode())[:12]
    runs.append({"run_id": uuid.uuid4().hex[:12], "crowdlens_version": __version__, "grid_hash": grid_hash, "cells": grid})
    atomic_write_bytes(record_path, (json.dumps({"runs": runs}, indent=2, sort_keys=True) + "\n").encode())
