"""End to end through the CLI: tiny quickstart, evaluate's outputs and refusals, sweep, summary, report."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from crowdlens.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("qs") / "run"
    result = runner.invoke(app, ["quickstart", "--tiny", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    paths = json.loads(result.stdout)
    assert paths["run"] == str(out) and Path(paths["report"]).is_file() and paths["recordings"].endswith("/recordings")
    return out


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, cwd=ROOT)


def test_quickstart_produces_report_tables_and_readable_recordings(quick):
    from crowdlens.viz.rerun_log import read_episode_recording

    assert (quick / "report" / "README.md").read_text().startswith("# crowdlens")
    assert list((quick / "report").glob("*.png"))
    ledger = json.loads((quick / "reproduce.json").read_text())
    assert [s["name"] for s in ledger["stages"]][:2] == ["generate", "train sarl policy s0"]
    assert ledger["environment"]["versions"]["crowdlens"] and ledger["environment"]["torch_threads"] >= 1
    assert set(ledger["models"]) == {f"s{seed}/sarl{kind}" for seed in (0, 1) for kind in ("", "-flow", "-ldm")}
    for cell in ("sarl-cql_circle4_s0", "sarl-cql-ldm_circle4_default_cal_s0", "force_circle4"):
        episodes = pl.read_parquet(quick / "eval" / cell / "episodes.parquet")
        assert episodes.height == 6
        for rel in episodes["recording"].drop_nulls():
            rec = read_episode_recording(quick / "eval" / cell / rel)
            assert rec.application_id == "crowdlens" and rec.steps.height > 0


def test_the_quickstart_on_ray_evaluates_like_the_local_one(quick, tmp_path):
    """The tiny protocol with every training and cell a task of a Ray instance the run starts (``reproduce --backend
    ray`` without ``--address``): the tables of the local run, whose process and worker processes did the same work."""
    pytest.importorskip("ray")
    from crowdlens.config import Backend, quickstart_config
    from crowdlens.experiments.pipeline import Pipeline

    on_ray = tmp_path / "ray"
    Pipeline(quickstart_config(tiny=True), on_ray).run(backend=Backend(kind="ray", workers=2), report=False)
    cells = sorted(d.name for d in (quick / "eval").iterdir() if d.is_dir())
    assert cells == sorted(d.name for d in (on_ray / "eval").iterdir() if d.is_dir())
    assert any(name.startswith("sarl-cql-ldm") for name in cells)
    timing = ("decision_ms_mean", "decision_ms_p95")  # per-episode latencies
    for name in cells:
        local, remote = (pl.read_parquet(root / "eval" / name / "episodes.parquet").drop(timing) for root in (quick, on_ray))
        assert local.equals(remote), name


def test_learned_cells_are_averaged_over_the_training_seeds(quick):
    numbers = json.loads((quick / "report" / "numbers.json").read_text())
    ours = numbers["table1"]["Att-CQL"]["ours"]
    per_seed = [pl.read_parquet(quick / "eval" / f"sarl-cql_circle4_s{seed}" / "episodes.parquet") for seed in (0, 1)]
    rates = [float((frame["outcome"] == "success").mean()) for frame in per_seed]
    assert ours["seeds"] == 2 and ours["episodes"] == sum(frame.height for frame in per_seed)
    assert ours["sr"] == pytest.approx(np.mean(rates)) and ours["sr_std"] == pytest.approx(np.std(rates, ddof=1))
    assert numbers["table1"]["Force-based"]["ours"]["seeds"] == 1  # a rule-based cell is evaluated once
    assert sorted(p.name for p in (quick / "detectors").iterdir()) == ["s0", "s1"]


def test_the_default_detector_runs_at_each_seeds_calibrated_threshold(quick):
    for seed in (0, 1):
        calibration = json.loads((quick / "models" / f"s{seed}" / "calibration" / "sarl-cql-ldm-default.json").read_text())
        assert calibration["kind"] == "calibration" and calibration["config"]["target"] == {"kind": "cr", "value": 0.04}
        cell = quick / "eval" / f"sarl-cql-ldm_circle4_default_cal_s{seed}"
        steps = pl.read_parquet(cell / "steps.parquet") if seed == 0 else None
        manifest = json.loads((cell / "manifest.json").read_text())
        assert manifest["config"]["method"]["delta"] == pytest.approx(calibration["threshold"])
        assert "calibration" in json.dumps(manifest)
        if steps is not None:
            np.testing.assert_allclose(steps["delta_nats"].to_numpy(), calibration["threshold"], rtol=1e-6)


def test_recordings_hold_every_step_of_steps_parquet(quick):
    from crowdlens.viz.rerun_log import read_episode_steps

    cell = quick / "eval" / "sarl-cql-ldm_circle4_default_cal_s0"
    steps = pl.read_parquet(cell / "steps.parquet")
    episodes = pl.read_parquet(cell / "episodes.parquet")
    assert episodes["recording"].null_count() == 0
    for row in episodes.iter_rows(named=True):
        recorded = read_episode_steps(cell / row["recording"])
        table = steps.filter(pl.col("episode_seed") == row["episode_seed"]).sort("step")
        assert recorded.height == table.height == row["steps"]
        np.testing.assert_allclose(recorded["ldm_value_nats"].to_numpy(), table["ldm_value_nats"].to_numpy(), rtol=1e-6)
        np.testing.assert_allclose(recorded["delta_nats"].to_numpy(), table["delta_nats"].to_numpy(), rtol=1e-6)
        assert recorded["switch"].to_list() == table["switch"].to_list()
        assert recorded["controller"].cast(pl.String).to_list() == table["controller"].cast(pl.String).to_list()


def test_sweep_is_resumable_and_summary_reads_every_cell(quick, tmp_path):
    policy = quick / "models" / "s0" / "sarl" / "policy.safetensors"
    ldm = quick / "models" / "s0" / "sarl-ldm" / "ldm.safetensors"
    out = tmp_path / "grid"
    args = [
        "sweep",
        "--methods",
        "cql-ldm,force",
        "--humans",
        "3",
        "--k",
        "-1,1",
        "--episodes",
        "3",
        "--policy",
        str(policy),
        "--ldm",
        str(ldm),
        "--record",
        "none",
        "--out",
        str(out),
    ]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    cells = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert cells == ["cql-ldm_circle3_k+1.00", "cql-ldm_circle3_k-1.00", "force_circle3"]
    # interrupt one cell: remove it and leave the staging leftover of a dead process, beside the
    # staging of a live one (a concurrent run's, kept); the rerun redoes only the missing cell
    stamp = (out / "force_circle3" / "episodes.parquet").stat().st_mtime_ns
    shutil.rmtree(out / "cql-ldm_circle3_k+1.00")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    (out / f".cql-ldm_circle3_k+1.00.{dead}.x.part").mkdir()
    live = out / f".force_circle3.{os.getppid()}.y.part"
    live.mkdir()
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.output
    assert (out / "force_circle3" / "episodes.parquet").stat().st_mtime_ns == stamp
    assert live.is_dir()
    live.rmdir()
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == cells
    table = json.loads(runner.invoke(app, ["summary", str(out), "--json"]).stdout)
    assert sorted(row["run_id"] for row in table) == cells
    assert {row["k"] for row in table if row["method"] == "cql-ldm"} == {-1.0, 1.0}


def test_report_command_rebuilds_a_report(quick, tmp_path):
    result = runner.invoke(app, ["report", str(quick), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    text = (tmp_path / "rep" / "README.md").read_text()
    assert "Table I" in text and "Provenance" in text


def test_report_of_the_eval_directory_is_refused_and_names_the_run_directory(quick, tmp_path):
    result = runner.invoke(app, ["report", str(quick / "eval"), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 2
    assert result.output.strip().endswith(f"pass its parent, {quick.resolve()}")
    assert not (tmp_path / "rep").exists()


def test_calibrate_then_evaluate_and_sweep_the_filter_at_the_chosen_threshold(quick, tmp_path):
    from crowdlens.viz.rerun_log import read_episode_steps

    policy = quick / "models" / "s0" / "sarl" / "policy.safetensors"
    ldm = quick / "models" / "s0" / "sarl-ldm" / "ldm.safetensors"
    models = ["--policy", str(policy), "--ldm", str(ldm)]
    small = ["--episodes", "4", "--humans", "3"]
    cal = tmp_path / "cal.json"
    made = runner.invoke(
        app,
        [
            "calibrate",
            "--method",
            "cql-ldm-filter",
            "--target-cr",
            "0.3",
            "--iterations",
            "2",
            *models,
            *small,
            "--out",
            str(cal),
            "--json",
        ],
    )
    assert made.exit_code == 0, made.output
    chosen = json.loads(made.stdout)
    record = json.loads(cal.read_text())
    assert record["kind"] == "calibration" and record["threshold"] == chosen["threshold"] and record["parameter"] == "delta"
    assert record["crowdlens_version"] and set(record["checkpoints"]) == {"policy", "ldm"}
    thresholds = [p["threshold"] for p in record["points"]]
    assert thresholds == sorted(thresholds) and chosen["threshold"] in thresholds
    if record["reached"]:
        assert next(p for p in record["points"] if p["threshold"] == chosen["threshold"])["cr"] <= 0.3

    out = tmp_path / "filtered"
    evaluated = runner.invoke(
        app, ["evaluate", "--method", "cql-ldm-filter", *models, *small, "--calibration", str(cal), "--steps", "--out", str(out)]
    )
    assert evaluated.exit_code == 0, evaluated.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["calibration"] == str(cal) and "cal.json" in manifest["inputs"]
    assert manifest["delta"] == pytest.approx(chosen["threshold"]) and manifest["config"]["method"]["delta"] == pytest.approx(
        chosen["threshold"]
    )
    steps = pl.read_parquet(out / "steps.parquet")
    assert steps["admissible_actions"].null_count() == 0 and steps["admissible_actions"].max() <= 81
    fallback = steps["controller"].cast(pl.String) == "fallback"
    assert ((steps["admissible_actions"] == 0) == fallback).all()
    override = steps.filter(~fallback)
    assert (override["filter_override"] == (override["action"] != override["policy_action"])).all()
    episodes = pl.read_parquet(out / "episodes.parquet")
    row = episodes.row(0, named=True)
    recorded = read_episode_steps(out / row["recording"])
    table = steps.filter(pl.col("episode_seed") == row["episode_seed"]).sort("step")
    assert recorded["admissible_actions"].to_list() == table["admissible_actions"].cast(pl.Int64).to_list()
    assert recorded["filter_override"].to_list() == table["filter_override"].to_list()

    grid = tmp_path / "grid"
    swept = runner.invoke(app, ["sweep", "--methods", "cql-ldm", *models, *small, "--calibration", str(cal), "--out", str(grid), "--json"])
    assert swept.exit_code == 0, swept.output
    assert sorted(p.name for p in grid.iterdir() if p.is_dir()) == sorted(
        ["cql-ldm_circle3_k-0.50", f"cql-ldm-filter_circle3_d{chosen['threshold']:.4g}"]
    )

    # test seeds inside the calibration's own episodes are refused before any cell runs
    reused = ["--seed", str(record["seed"] + 1), "--calibration", str(cal), "--out", str(tmp_path / "leak")]
    leaked = runner.invoke(app, ["sweep", "--methods", "cql-ldm", *models, *small, *reused])
    assert leaked.exit_code == 2 and "overlap the calibration episodes" in leaked.output and not (tmp_path / "leak").exists()

    # a threshold given beside the file, a file made for other checkpoints, and test seeds it chose
    # its threshold on are refused in one line
    for args, needle in (
        (["--method", "cql-ldm-filter", *models, "--calibration", str(cal), "--k", "0"], "drop --k"),
        (["--method", "cql-ldm-filter", *models, "--calibration", str(cal), "--seed", str(record["seed"])], "overlap the calibration"),
        (["--method", "cql-ldm", *models, "--calibration", str(cal)], "is for cql-ldm-filter"),
        (
            [
                "--method",
                "cql-ldm-filter",
                "--policy",
                str(quick / "models" / "s1" / "sarl" / "policy.safetensors"),
                "--ldm",
                str(quick / "models" / "s1" / "sarl-ldm" / "ldm.safetensors"),
                "--calibration",
                str(cal),
            ],
            "another",
        ),
    ):
        proc = _cli("evaluate", *args, "--episodes", "2", "--out", str(tmp_path / "refused"))
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and needle in lines[0], (args, proc.stderr)
        assert not (tmp_path / "refused").exists()


def test_reproduce_into_a_run_of_another_config_refuses_and_adds_nothing(tmp_path):
    (tmp_path / "reproduce.json").write_text(json.dumps({"config_hash": "not-this-one", "stages": []}))
    proc = _cli("reproduce", "--out", str(tmp_path))
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "holds a run of another config" in lines[0], proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reproduce.json"]
