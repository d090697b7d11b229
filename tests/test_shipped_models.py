"""The shipped models: listed, intact, and enough to evaluate every learned method on a fresh install."""

from __future__ import annotations

import json

import polars as pl
import pytest
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.provenance import file_sha256
from crowdlens.shipped import MAX_SHIPPED_BYTES, shipped_models

runner = CliRunner()


def test_the_manifest_lists_intact_files_within_the_budget() -> None:
    shipped = shipped_models()
    assert {f.role for f in shipped.files} >= {"policy", "ldm", "ensemble", "calibration"}
    for f in shipped.files:
        assert f.path.is_file() and file_sha256(f.path) == f.sha256 and f.path.stat().st_size == f.bytes
        assert f.command.startswith("crowdlens ")
    assert sum(f.bytes for f in shipped.files) <= MAX_SHIPPED_BYTES
    assert shipped.dataset["command"].startswith("crowdlens generate")
    listed = runner.invoke(app, ["models", "--json"])
    assert listed.exit_code == 0, listed.output
    assert [row["sha256"] for row in json.loads(listed.stdout)["files"]] == [f.sha256 for f in shipped.files]


@pytest.mark.parametrize("method", ["cql", "cql-ldm", "cql-ldm-filter", "cql-esm", "cql-esm-ne"])
def test_every_learned_method_evaluates_on_the_shipped_models(method: str, tmp_path) -> None:
    out = tmp_path / method
    result = runner.invoke(app, ["evaluate", "--method", method, "--episodes", "4", "--record", "none", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert pl.read_parquet(out / "episodes.parquet").height == 4
    assert not (out / "recordings").exists() and "(no episode recorded)" in result.output  # no recordings to point at
    manifest = json.loads((out / "manifest.json").read_text())
    shipped = {f.name: f.sha256 for f in shipped_models().files}
    assert manifest["inputs"] and all(shipped[name] == sha for name, sha in manifest["inputs"].items())


def test_the_shipped_calibration_sets_the_threshold(tmp_path) -> None:
    shipped = shipped_models()
    calibration = shipped.calibration("cql-ldm")
    assert calibration is not None
    chosen = json.loads(calibration.read_text())["threshold"]
    out = tmp_path / "calibrated"
    result = runner.invoke(
        app, ["evaluate", "--method", "cql-ldm", "--calibration", "shipped", "--episodes", "4", "--record", "none", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["delta"] == pytest.approx(chosen) and calibration.name in manifest["inputs"]


def test_an_unreachable_rt_target_keeps_the_fastest_threshold_and_says_so(tmp_path) -> None:
    out = tmp_path / "cal.json"
    args = ["calibrate", "--method", "cql-ldm", "--target-rt", "0.001", "--episodes", "2", "--iterations", "1", "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    record = json.loads(out.read_text())
    assert not record["reached"] and record["threshold"] == max(p["threshold"] for p in record["points"])
    assert "the fastest (highest) one is kept" in result.output
