"""Sweep wall time with one and two local worker processes, and on a 2-CPU local Ray instance (issue 12).

    python benchmarks/sweep.py [--grid detectors|rules] [--episodes 500] [--backend local|ray] [--json]

A 12-cell grid of 500-episode evaluations, recordings of the failures, runs once with
``--workers 1`` (in this process), once with ``--workers 2`` (this process and one spawned worker,
one torch thread each) and, with ``--backend ray``, twice more on a 2-CPU Ray instance: one that
the sweep starts and stops itself (its start-up and shutdown are in the figure), and one already
running and idle, started by ``ray start --head --num-cpus 2`` outside the timing and joined
with ``--address auto``, as on a cluster. Each run writes into a fresh directory.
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", choices=("detectors", "rules"), default="detectors")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="ray: also time a 2-CPU local Ray instance")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cells, paths = benchmark_grid(args.grid, args.episodes)
    runs = {"workers_1": Backend(workers=1), "workers_2": Backend(workers=2)}
    if args.backend == "ray":
        runs["ray_2cpu"] = Backend(kind="ray", workers=2)
        runs["ray_running_2cpu"] = Backend(kind="ray", address="auto", workers=2)
    report: dict[str, object] = {"grid": args.grid, "cells": len(cells), "episodes_per_cell": args.episodes}
    tables = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, backend in runs.items():
            out = Path(tmp) / name
            with running_ray(2) if backend.address == "auto" else contextlib.nullcontext():
                load_before = os.getloadavg()[0]
                start = time.perf_counter()
                run_sweep(cells, paths, out, backend=backend)
                report[f"wall_s_{name}"] = round(time.perf_counter() - start, 2)
            report[f"load_1min_{name}"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
            tables[name] = {c.name: pl.read_parquet(out / c.name / "episodes.parquet").drop(TIMING) for c in cells}
    one = float(report["wall_s_workers_1"])  # type: ignore[arg-type]
    report["ratio_workers_2"] = round(float(report["wall_s_workers_2"]) / one, 3)  # type: ignore[arg-type]
    if "ray_2cpu" in runs:
        for name in ("ray_2cpu", "ray_running_2cpu"):
            report[f"ratio_{name}"] = round(float(report[f"wall_s_{name}"]) / one, 3)  # type: ignore[arg-type]
        report["ray_overhead_s"] = round(float(report["wall_s_ray_2cpu"]) - float(report["wall_s_workers_2"]), 2)  # type: ignore[arg-type]
    report["tables_equal"] = all(tables[name][cell].equals(tables["workers_1"][cell]) for name in tables for cell in tables[name])
    if args.json:
        print(json.dumps(report))
        return
    line = (
        f"{args.grid}: {report['cells']} cells × {args.episodes} episodes: workers 1 {report['wall_s_workers_1']} s, "
        f"workers 2 {report['wall_s_workers_2']} s (ratio {report['ratio_workers_2']}; bar ≤ 0.6)"
    )
    if "ray_2cpu" in runs:
        line += (
            f", Ray 2 CPUs {report['wall_s_ray_2cpu']} s (ratio {report['ratio_ray_2cpu']}; bar ≤ 0.6; "
            f"overhead over workers 2 {report['ray_overhead_s']} s, bar ≤ 10 s), "
            f"a running 2-CPU Ray instance {report['wall_s_ray_running_2cpu']} s (ratio {report['ratio_ray_running_2cpu']})"
        )
    print(
        f"{line}; tables equal: {report['tables_equal']}; load (1 min, before/after): "
        + ", ".join(f"{name} {report[f'load_1min_{name}']}" for name in runs)
    )


if __name__ == "__main__":
    main()
