"""Sweeps side by side: one writer per directory, parallel workers with the same tables, runs never merged."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
from fakes import console, cores_probe, probed_cores
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.config import EvalConfig
from crowdlens.eval.methods import method_spec
from crowdlens.experiments.sweep import estimated_cost, grid
from crowdlens.experiments.tasks import Task, run_tasks
from crowdlens.locks import LOCK_NAME, owned_directory

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
GRID = ["--methods", "force,orca", "--humans", "2,3", "--episodes", "6", "--record", "failures", "--json"]
TIMING = ("decision_ms_mean", "decision_ms_p95")


def _tables(sweep: Path) -> dict[str, pl.DataFrame]:
    return {d.name: pl.read_parquet(d / "episodes.parquet").drop(TIMING) for d in sorted(sweep.iterdir()) if d.is_dir()}


def test_two_workers_give_the_tables_of_one(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    assert runner.invoke(app, ["sweep", "--out", str(one), *GRID]).exit_code == 0
    result = runner.invoke(app, ["sweep", "--out", str(two), "--workers", "2", *GRID])
    assert result.exit_code == 0, result.output
    a, b = _tables(one), _tables(two)
    assert list(a) == list(b) == ["force_circle2", "force_circle3", "orca_circle2", "orca_circle3"]
    for name in a:
        assert a[name].equals(b[name]), name
    record = json.loads((two / "sweep.json").read_text())
    assert len(record["runs"]) == 1 and len(record["runs"][0]["cells"]) == 4 and not (two / LOCK_NAME).exists()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2, reason="needs core affinity and 2 cores")
@pytest.mark.parametrize("short_tasks", [True, False])
def test_tasks_that_fill_every_core_run_on_cores_of_their_own(tmp_path, short_tasks):
    cores = os.sched_getaffinity(0)
    outs = [tmp_path / f"task{i}" for i in range(len(cores))]
    run_tasks([Task(f"probe {i}", out, "", cores_probe(out)) for i, out in enumerate(outs)], workers=len(cores), short_tasks=short_tasks)
    seen = [probed_cores(out.read_text()) for out in outs]
    # The tasks started together, one per core: each ran on one core, no two on the same one.
    assert all(len(s) == 1 for s in seen) and set().union(*seen) == cores, seen
    assert os.sched_getaffinity(0) == cores  # the driver's thread was never bound
    # A task of two cores gets two; fewer workers than cores leave the kernel to place the tasks.
    wide, unbound = tmp_path / "wide", tmp_path / "unbound"
    run_tasks([Task("wide", wide, "", cores_probe(wide), cpus=2)], workers=len(cores), short_tasks=short_tasks)
    run_tasks([Task("unbound", unbound, "", cores_probe(unbound))], workers=len(cores) - 1, short_tasks=short_tasks)
    assert len(probed_cores(wide.read_text())) == 2 and probed_cores(unbound.read_text()) == cores


def test_a_second_writer_is_refused_in_one_line_and_a_dead_owner_is_taken_over(monkeypatch, capsys, tmp_path):
    out = tmp_path / "grid"
    out.mkdir()  # made by the owner below, it would go with its lock (it stays empty)
    with owned_directory(out):  # a live run (this process) holds the directory; the lock is not re-entrant
        code, lines, _ = console(monkeypatch, capsys, "sweep", "--out", str(out), *GRID)
        assert code == 2 and len(lines) == 1 and "in use by another crowdlens run" in lines[0] and f"pid {os.getpid()}" in lines[0]
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout)
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead, "host": os.uname().nodename}))  # a crashed owner's lock
    assert runner.invoke(app, ["sweep", "--out", str(out), *GRID]).exit_code == 0
    assert not (out / LOCK_NAME).exists() and (out / "force_circle2" / "episodes.parquet").is_file()


def test_a_sweep_log_that_is_not_one_is_kept_aside_and_a_new_log_started(tmp_path):
    args = ["sweep", "--methods", "force", "--humans", "2", "--episodes", "2", "--record", "none"]
    for text in ('{"runs": [{"run_id": "ab', '{"runs": 5}'):  # cut short; JSON of another shape
        out = tmp_path / str(len(text))
        out.mkdir()
        (out / "sweep.json").write_text(text)
        result = runner.invoke(app, [*args, "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert (out / "sweep.json.unreadable").read_text() == text  # its bytes are not lost
        assert len(json.loads((out / "sweep.json").read_text())["runs"]) == 1


def test_summary_keeps_two_sweeps_with_the_same_cell_names_apart(tmp_path):
    for name, episodes in (("a", "6"), ("b", "4")):
        args = ["sweep", "--out", str(tmp_path / name), "--methods", "force", "--humans", "2", "--episodes", episodes, "--record", "none"]
        assert runner.invoke(app, args).exit_code == 0
    result = runner.invoke(app, ["summary", str(tmp_path), "--json"])
    assert result.exit_code == 0, result.output
    rows = {row["run_id"]: row["episodes"] for row in json.loads(result.stdout)}
    assert rows == {"a/force_circle2": 6, "b/force_circle2": 4}  # not one cell of 10 episodes
    assert "2 runs of cell force_circle2" in result.stderr
    # Several directories: keyed under their common parent; a run under two of them is counted once.
    a, b = tmp_path / "a", tmp_path / "b" / "force_circle2"
    result = runner.invoke(app, ["summary", str(a), str(b), str(a / "force_circle2"), "--json"])
    assert result.exit_code == 0, result.output
    assert {row["run_id"]: row["episodes"] for row in json.loads(result.stdout)} == rows
    result = runner.invoke(app, ["summary", str(a), str(tmp_path / "nowhere")])
    assert result.exit_code == 2 and "no episodes.parquet under" in result.stderr and "nowhere" in result.stderr


def test_cells_start_longest_first_by_method_and_crowd():
    # The order only balances the workers (results do not depend on it): a 4-human ensemble cell
    # outlasts a 4-human cql cell, and any cell at 8 humans one at 4 (measured, benchmarks/sweep.py).
    cells = {
        c.name: estimated_cost(c)
        for c in grid(EvalConfig(), methods=[method_spec(m) for m in ("cql", "cql-esm-ne", "orca")], scenarios=["circle"], humans=[4, 8])
    }
    assert cells["cql-esm-ne_circle4_q0.90"] > cells["cql_circle4"] > cells["orca_circle4"]
    assert (
        min(cells[f"{m}_circle8"] for m in ("cql", "orca")) > cells["orca_circle4"]
        and cells["cql_circle8"] > cells["cql-esm-ne_circle4_q0.90"]
    )
