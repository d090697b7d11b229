"""Sweep wall time with one and two local worker processes, and on a 2-CPU local Ray instance (issue 12).

    python benchmarks/sweep.py [--grid detectors|rules] [--episodes 500] [--backend local|ray] [--rounds 1] [--json]

A 12-cell grid of 500-episode evaluations, recordings of the failures, runs once with
``--workers 1`` (in this process), once with ``--workers 2`` (this process and one spawned worker,
one torch thread each) and, with ``--backend ray``, twice more on a 2-CPU Ray instance: one that
the sweep starts and stops itself (its start-up and shutdown are in the figure), and one already
running and idle, started by ``ray start --head --num-cpus 2`` outside the timing and joined
with ``--address auto``, as on a cluster. Each run writes into a fresh directory. ``--rounds R``
repeats every run R times in turn and reports the medians, each ratio taken within its round:
this VM's speed drifts within an hour (benchmarks/README.md gives measured examples), which one
round cannot tell from a backend's cost.
The grid:

* ``detectors`` (default; a researcher's grid of detectors × crowd sizes): cql, cql-ldm,
  cql-ldm-filter and cql-esm-ne on the shipped models at their default thresholds × circle
  crossing with 4, 6 and 8 humans;
* ``rules`` (the cheapest cells, where fixed start-up costs weigh most): force and orca × circle
  and street crossing × 4, 6 and 8 humans.

Bars (2-core machine):

* ``--workers 2`` and the Ray instance take at most 0.6× the ``--workers 1`` wall time;
* Ray's start-up and task overhead, the started instance's wall time minus ``--workers 2``'s, is
  at most 10 s.

The tables of every run are compared with the first (equal but for the timing columns). The
1-minute load average before and after each run is reported beside the figures: another job on
the machine invalidates them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import polars as pl

from crowdlens.config import Backend, EvalConfig
from crowdlens.eval.methods import CheckpointPaths, method_spec
from crowdlens.experiments.sweep import SweepCell, grid, run_sweep
from crowdlens.shipped import shipped_models

TIMING = ("decision_ms_mean", "decision_ms_p95")
RAY_SETTLE_S = 10.0
"""Seconds a fresh ``ray start`` is left alone before the timing: its agents use both cores for about 5 s."""


def benchmark_grid(name: str, episodes: int) -> tuple[list[SweepCell], CheckpointPaths]:
    base = EvalConfig(episodes=episodes, record="failures")
    if name == "rules":
        return grid(
            base, methods=[method_spec(m) for m in ("force", "orca")], scenarios=["circle", "street"], humans=[4, 6, 8]
        ), CheckpointPaths()
    shipped = shipped_models()
    paths = CheckpointPaths(policy=shipped.path("policy"), ldm=shipped.path("ldm"), ensemble=shipped.path("ensemble"))
    methods = [method_spec(m) for m in ("cql", "cql-ldm", "cql-ldm-filter", "cql-esm-ne")]
    return grid(base, methods=methods, scenarios=["circle"], humans=[4, 6, 8]), paths


@contextlib.contextmanager
def running_ray(cpus: int) -> Iterator[None]:
    """An idle Ray head on this machine for the block (``ray start``; its start, settling and stop are not timed)."""
    ray = str(Path(sys.executable).with_name("ray"))
    start = [ray, "start", "--head", f"--num-cpus={cpus}", "--include-dashboard=false", "--disable-usage-stats"]
    subprocess.run(start, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    time.sleep(RAY_SETTLE_S)
    try:
        yield
    finally:
        subprocess.run([ray, "stop"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)


def time_sweep(cells: list[SweepCell], paths: CheckpointPaths, out: Path, backend: Backend) -> tuple[float, list[float]]:
    """Wall seconds of one sweep into ``out``, and the 1-minute load average before and after it."""
    with running_ray(2) if backend.address == "auto" else contextlib.nullcontext():
        load_before = os.getloadavg()[0]
        start = time.perf_counter()
        run_sweep(cells, paths, out, backend=backend)
        wall = time.perf_counter() - start
    return wall, [round(load_before, 2), round(os.getloadavg()[0], 2)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", choices=("detectors", "rules"), default="detectors")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="ray: also time a 2-CPU local Ray instance")
    parser.add_argument("--rounds", type=int, default=1, help="rounds of every run in turn; figures are the medians")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    cells, paths = benchmark_grid(args.grid, args.episodes)
    runs = {"workers_1": Backend(workers=1), "workers_2": Backend(workers=2)}
    if args.backend == "ray":
        runs["ray_2cpu"] = Backend(kind="ray", workers=2)
        runs["ray_running_2cpu"] = Backend(kind="ray", address="auto", workers=2)
    walls: dict[str, list[float]] = {name: [] for name in runs}
    loads: dict[str, list[list[float]]] = {name: [] for name in runs}
    reference: dict[str, pl.DataFrame] = {}
    tables_equal = True
    with tempfile.TemporaryDirectory() as tmp:
        for round_ in range(args.rounds):
            for name, backend in runs.items():
                out = Path(tmp) / f"{name}_{round_}"
                wall, load = time_sweep(cells, paths, out, backend)
                walls[name].append(round(wall, 2))
                loads[name].append(load)
                for cell in cells:
                    table = pl.read_parquet(out / cell.name / "episodes.parquet").drop(TIMING)
                    tables_equal &= reference.setdefault(cell.name, table).equals(table)
    # Within a round, not across rounds (the module docstring says why).
    ratios = {name: [w / one for w, one in zip(walls[name], walls["workers_1"], strict=True)] for name in runs if name != "workers_1"}
    report: dict[str, object] = {"grid": args.grid, "cells": len(cells), "episodes_per_cell": args.episodes, "rounds": args.rounds}
    for name in runs:
        report[f"wall_s_{name}"] = round(statistics.median(walls[name]), 2)
        report[f"wall_s_{name}_rounds"] = walls[name]
        report[f"load_1min_{name}"] = loads[name]
    for name, values in ratios.items():
        report[f"ratio_{name}"] = round(statistics.median(values), 3)
        report[f"ratio_{name}_rounds"] = [round(v, 3) for v in values]
    if "ray_2cpu" in runs:
        overheads = [r - w for r, w in zip(walls["ray_2cpu"], walls["workers_2"], strict=True)]
        report["ray_overhead_s"] = round(statistics.median(overheads), 2)
        report["ray_overhead_s_rounds"] = [round(v, 2) for v in overheads]
    report["tables_equal"] = tables_equal
    if args.json:
        print(json.dumps(report))
        return

    def figure(key: str, unit: str = "") -> str:
        spread = report[f"{key}_rounds"]
        return f"{report[key]}{unit}" + (f" (rounds {spread})" if args.rounds > 1 else "")

    line = (
        f"{args.grid}: {report['cells']} cells × {args.episodes} episodes, {args.rounds} round(s), medians: "
        f"workers 1 {figure('wall_s_workers_1', ' s')}, workers 2 {figure('wall_s_workers_2', ' s')} "
        f"(ratio {figure('ratio_workers_2')}; bar ≤ 0.6)"
    )
    if "ray_2cpu" in runs:
        line += (
            f", Ray 2 CPUs {figure('wall_s_ray_2cpu', ' s')} (ratio {figure('ratio_ray_2cpu')}; bar ≤ 0.6; "
            f"overhead over workers 2 {figure('ray_overhead_s', ' s')}, bar ≤ 10 s), "
            f"a running 2-CPU Ray instance {figure('wall_s_ray_running_2cpu', ' s')} (ratio {figure('ratio_ray_running_2cpu')})"
        )
    print(f"{line}; tables equal: {report['tables_equal']}; load (1 min, before/after): " + ", ".join(f"{n} {loads[n]}" for n in runs))


if __name__ == "__main__":
    main()
