"""--tensorboard on the train commands: the curves of metrics.parquet, read back from the event file."""

from __future__ import annotations

import json

import polars as pl
import pytest
from fakes import generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.data.generate import generate_dataset

runner = CliRunner()


def test_tensorboard_events_hold_every_logged_metric(tmp_path):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    data = tmp_path / "d.mcap"
    generate_dataset(data, generate_cfg(episodes=4, seed=0))
    sets = ["n_steps=20", "log_every=10", "checkpoint_every=20", "batch_size=16"]
    args = ["train", "policy", "--dataset", str(data), "--out", str(tmp_path / "run"), "--tensorboard", str(tmp_path / "tb"), "--json"]
    result = runner.invoke(app, args + [arg for item in sets for arg in ("--set", item)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["steps"] == 20 and summary["checkpoint"].endswith("policy.safetensors")

    events = event_accumulator.EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    metrics = pl.read_parquet(tmp_path / "run" / "metrics.parquet")
    assert set(events.Tags()["scalars"]) == set(metrics["name"])
    for name, rows in metrics.group_by("name"):
        logged = events.Scalars(str(name[0]))
        assert [e.step for e in logged] == rows["step"].to_list()
        assert [e.value for e in logged] == pytest.approx(rows["value"].to_list(), rel=1e-6)  # float32 in the event file
