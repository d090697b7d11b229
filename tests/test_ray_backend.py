"""The Ray backend on a real local Ray instance: the local tables (sweep; the pipeline's are in test_pipeline_cli.py), resume across
backends, one-line errors."""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
import torch
from fakes import console, cores_probe, probed_cores
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.config import EvalConfig
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CheckpointPaths, method_spec
from crowdlens.experiments.evaluate import EvaluateJob
from crowdlens.experiments.tasks import Task, TaskEvent, run_tasks

ray = pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
GRID = ["--methods", "force,orca", "--humans", "2,3", "--episodes", "6", "--record", "failures", "--json"]
CELLS = ["force_circle2", "force_circle3", "orca_circle2", "orca_circle3"]
TIMING = ("decision_ms_mean", "decision_ms_p95")  # per-episode latencies
SUMMARY_TIMING = ("decision_ms", "decision_ms_p95")


def test_ray_options_are_checked_in_one_line(monkeypatch, capsys, tmp_path):
    result = runner.invoke(app, ["sweep", "--out", str(tmp_path / "x"), "--address", "auto", *GRID])
    assert result.exit_code == 2 and "--backend ray" in result.output
    # No cluster to join: one line, exit 2. (`auto` finds any Ray running on this host, so this
    # test comes before the module's instance starts.)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    code, lines, _ = console(monkeypatch, capsys, "sweep", "--out", str(tmp_path / "y"), "--backend", "ray", "--address", "auto", *GRID)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("crowdlens: error: cannot connect to Ray at auto"), lines
    assert not (tmp_path / "y" / "force_circle2").exists() and not ray.is_initialized()


def test_the_tasks_of_an_instance_started_for_the_run_are_not_deprioritized(tmp_path):
    # Ray's workers default to niceness 15, below every other process: beside another job the
    # run's tasks starved (a sweep 15x slower than the local backend). Before the module's instance.
    out = tmp_path / "probe"
    probe = functools.partial(subprocess.run, ["sh", "-c", f'test "$(nice)" -eq {os.nice(0)} && touch "{out}"'], check=True)
    run_tasks([Task("probe niceness", out, "", probe)], workers=1, backend="ray")
    assert out.exists() and not ray.is_initialized()


@pytest.fixture(scope="module")
def ray_instance():
    """One 2-CPU Ray instance for the module; the backend uses a connection it finds and leaves it open."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The grid on the local backend: the reference every Ray run is compared with."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    result = runner.invoke(app, ["sweep", "--out", str(out), *GRID])
    assert result.exit_code == 0, result.output
    return out


def _tables(sweep: Path) -> dict[str, tuple[pl.DataFrame, pl.DataFrame, list[str]]]:
    """Per cell: episodes and summary without the timing columns, and the recordings' names."""
    return {
        d.name: (
            pl.read_parquet(d / "episodes.parquet").drop(TIMING),
            pl.read_parquet(d / "summary.parquet").drop(SUMMARY_TIMING),
            sorted(p.name for p in (d / "recordings").glob("*")) if (d / "recordings").is_dir() else [],
        )
        for d in sorted(sweep.iterdir())
        if d.is_dir()
    }


def _assert_same(a: Path, b: Path) -> None:
    left, right = _tables(a), _tables(b)
    assert list(left) == list(right) == CELLS
    for name in CELLS:
        for x, y in zip(left[name], right[name], strict=True):
            assert x.equals(y) if isinstance(x, pl.DataFrame) else x == y, name


def test_a_sweep_on_ray_gives_the_tables_of_the_local_backend(ray_instance, local_sweep, tmp_path):
    out = tmp_path / "ray"
    result = runner.invoke(app, ["sweep", "--out", str(out), "--backend", "ray", *GRID])
    assert result.exit_code == 0, result.output
    _assert_same(local_sweep, out)
    assert ray.is_initialized()  # a connection the backend found is left to its owner


@pytest.mark.parametrize(("first", "then"), [("local", "ray"), ("ray", "local")])
def test_a_killed_sweep_resumes_on_the_other_backend(ray_instance, local_sweep, tmp_path, first, then):
    out = tmp_path / "grid"
    # The sweep "killed" after its 2-human cells: those are finished, a 3-human cell was being written.
    part = ["sweep", "--out", str(out), "--backend", first, *GRID]
    part[part.index("2,3")] = "2"
    assert runner.invoke(app, part).exit_code == 0
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout)
    leftover = out / f".orca_circle3.{dead}.abc123.part"
    (leftover / "recordings").mkdir(parents=True)
    before = {name: (out / name / "episodes.parquet").stat().st_mtime_ns for name in ("force_circle2", "orca_circle2")}

    result = runner.invoke(app, ["sweep", "--out", str(out), "--backend", then, "--workers", "2", *GRID])
    assert result.exit_code == 0, result.output
    assert {name: (out / name / "episodes.parquet").stat().st_mtime_ns for name in before} == before  # skipped, not redone
    assert not leftover.exists()
    _assert_same(local_sweep, out)


def test_ray_tasks_run_after_their_dependencies_and_report_progress(ray_instance, tmp_path):
    cfg = EvalConfig(episodes=2, record="none")
    first, second = tmp_path / "first", tmp_path / "second"
    tasks = [
        Task("evaluate second", second, "", EvaluateJob(method_spec("orca"), cfg, CheckpointPaths(), second), deps=("evaluate first",)),
        Task("evaluate first", first, "", EvaluateJob(method_spec("force"), cfg, CheckpointPaths(), first)),
    ]
    events: list[TaskEvent] = []
    seconds = run_tasks(tasks, workers=2, on_event=events.append, backend="ray")
    assert [(e.kind, e.task.name) for e in events] == [
        ("started", "evaluate first"),
        ("finished", "evaluate first"),
        ("started", "evaluate second"),
        ("finished", "evaluate second"),
    ]
    assert set(seconds) == {"evaluate first", "evaluate second"} and events[-1].finished == 2
    assert first.is_dir() and second.is_dir()


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) != 2, reason="the module's instance has 2 CPUs: needs 2 cores"
)
def test_ray_tasks_on_this_machine_alone_run_on_cores_of_their_own(ray_instance, tmp_path):
    outs = [tmp_path / "a", tmp_path / "b"]
    run_tasks([Task(f"probe {out.name}", out, "", cores_probe(out)) for out in outs], workers=2, backend="ray")
    seen = [probed_cores(out.read_text()) for out in outs]
    assert all(len(s) == 1 for s in seen) and seen[0] != seen[1], seen


def test_a_user_error_in_a_ray_task_is_the_local_one(ray_instance, tmp_path):
    missing = tmp_path / "missing" / "policy.safetensors"

    def failing(out: Path) -> list[Task]:
        job = EvaluateJob(method_spec("cql"), EvalConfig(episodes=2, record="none"), CheckpointPaths(policy=missing), out)
        return [Task("evaluate cql", out, "", job)]

    with pytest.raises(CrowdlensError) as local:
        run_tasks(failing(tmp_path / "local"), workers=1, in_process=True)
    with pytest.raises(CrowdlensError) as remote:
        run_tasks(failing(tmp_path / "ray"), workers=2, backend="ray")
    assert type(remote.value) is CrowdlensError and str(remote.value) == str(local.value)
    assert "\n" not in str(remote.value)


def test_without_ray_the_backend_says_how_to_install_it(monkeypatch):
    from crowdlens.experiments.ray_backend import _import_ray

    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` does when it is not installed
    with pytest.raises(CrowdlensError, match=r"pip install 'crowdlens\[ray\]'"):
        _import_ray()


def test_a_seed_list_on_ray_trains_what_one_training_alone_does(ray_instance, tmp_path):
    from fakes import generate_cfg

    from crowdlens.data.generate import generate_dataset
    from crowdlens.train.checkpoint import read_checkpoint

    dataset = tmp_path / "d.mcap"
    generate_dataset(dataset, generate_cfg(episodes=2, seed=0, viz_topics=False))
    tiny = ["--dataset", str(dataset), "--set", "n_steps=20", "--set", "log_every=10", "--set", "batch_size=16"]
    result = runner.invoke(app, ["train", "policy", *tiny, "--seeds", "0,1", "--out", str(tmp_path / "ray"), "--backend", "ray"])
    assert result.exit_code == 0, result.output
    alone = runner.invoke(app, ["train", "policy", *tiny, "--seed", "1", "--threads", "1", "--out", str(tmp_path / "alone")])
    assert alone.exit_code == 0, alone.output
    a = read_checkpoint(tmp_path / "ray" / "s1" / "policy.safetensors").tensors
    b = read_checkpoint(tmp_path / "alone" / "policy.safetensors").tensors
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "ray" / "s0" / "policy.safetensors").is_file()
