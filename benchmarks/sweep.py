"""Sweep wall time with one and with two worker processes (issue 12).

    python benchmarks/sweep.py [--episodes 500] [--json]

A 12-cell grid — the rule-based methods force and orca × circle and street crossing × 4, 6 and
8 humans, 500 episodes each, recordings of the failures — runs once with ``--workers 1`` (in this
process) and once with ``--workers 2`` (two spawned processes, one torch thread each), each into
a fresh directory. Bar: the 2-worker sweep takes at most 0.6× the 1-worker wall time on a 2-core
machine. The tables of the two runs are compared too (they must be equal but for the timing
columns).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import polars as pl

from crowdlens.config import EvalConfig
from crowdlens.eval.methods import CheckpointPaths, method_spec
from crowdlens.experiments.sweep import grid, run_sweep

TIMING = ("decision_ms_mean", "decision_ms_p95")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cells = grid(
        EvalConfig(episodes=args.episodes, record="failures"),
        methods=[method_spec("force"), method_spec("orca")],
        scenarios=["circle", "street"],
        humans=[4, 6, 8],
    )
    report: dict[str, object] = {"cells": len(cells), "episodes_per_cell": args.episodes}
    tables = {}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}"
            start = time.perf_counter()
            run_sweep(cells, CheckpointPaths(), out, workers=workers)
            report[f"wall_s_workers_{workers}"] = round(time.perf_counter() - start, 2)
            tables[workers] = {c.name: pl.read_parquet(out / c.name / "episodes.parquet").drop(TIMING) for c in cells}
    report["ratio_2_over_1"] = round(float(report["wall_s_workers_2"]) / float(report["wall_s_workers_1"]), 3)  # type: ignore[arg-type]
    report["tables_equal"] = all(tables[1][name].equals(tables[2][name]) for name in tables[1])
    if args.json:
        print(json.dumps(report))
        return
    print(
        f"{report['cells']} cells × {args.episodes} episodes: workers 1 {report['wall_s_workers_1']} s, "
        f"workers 2 {report['wall_s_workers_2']} s (ratio {report['ratio_2_over_1']}; bar ≤ 0.6); "
        f"tables equal: {report['tables_equal']}"
    )


if __name__ == "__main__":
    main()
