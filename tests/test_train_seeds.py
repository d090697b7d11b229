"""``train policy|ensemble --seeds``: one training per seed as if alone, resumable, refusing finished seeds made otherwise."""

from __future__ import annotations

import pytest
import torch
from fakes import generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.data.generate import generate_dataset
from crowdlens.train.checkpoint import read_checkpoint
from crowdlens.train.loop import RESUME_DIR

runner = CliRunner()
TINY = ["--set", "n_steps=30", "--set", "log_every=10", "--set", "checkpoint_every=10", "--set", "batch_size=16"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("seeds") / "d.mcap"
    generate_dataset(path, generate_cfg(episodes=2, seed=0, viz_topics=False))
    return path


def _tensors(path):
    return read_checkpoint(path).tensors


def _equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_seed_list_trains_each_seed_as_alone_and_resumes(dataset, tmp_path):
    out = tmp_path / "seeds"
    args = ["train", "policy", "--dataset", str(dataset), "--seeds", "0,3", "--out", str(out), "--workers", "2", *TINY]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    alone = runner.invoke(
        app, ["train", "policy", "--dataset", str(dataset), "--seed", "3", "--threads", "1", "--out", str(tmp_path / "alone"), *TINY]
    )
    assert alone.exit_code == 0, alone.output
    assert _equal(_tensors(out / "s3" / "policy.safetensors"), _tensors(tmp_path / "alone" / "policy.safetensors"))
    assert not _equal(_tensors(out / "s0" / "policy.safetensors"), _tensors(out / "s3" / "policy.safetensors"))

    # a rerun skips the finished seed and trains the missing one
    stamp = (out / "s0" / "policy.safetensors").stat().st_mtime_ns
    first = _tensors(out / "s3" / "policy.safetensors")
    (out / "s3" / "policy.safetensors").unlink()
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.output
    assert (out / "s0" / "policy.safetensors").stat().st_mtime_ns == stamp
    assert _equal(_tensors(out / "s3" / "policy.safetensors"), first) and not (out / "s3" / RESUME_DIR).exists()

    # a finished seed made with other hyperparameters is refused, untouched, unless --overwrite
    other = ["train", "policy", "--dataset", str(dataset), "--seeds", "0", "--out", str(out), *TINY[:-2], "--set", "batch_size=8"]
    refused = runner.invoke(app, other)
    assert refused.exit_code == 2 and "other hyperparameters" in refused.stderr and "--overwrite" in refused.stderr
    assert (out / "s0" / "policy.safetensors").stat().st_mtime_ns == stamp
    redone = runner.invoke(app, [*other, "--overwrite", "--json"])
    assert redone.exit_code == 0, redone.output
    assert read_checkpoint(out / "s0" / "policy.safetensors").meta["config"]["batch_size"] == 8


def test_an_ensemble_seed_list(dataset, tmp_path):
    out = tmp_path / "ens"
    args = ["train", "ensemble", "--dataset", str(dataset), "--members", "2", "--seeds", "5", "--out", str(out), *TINY]
    assert runner.invoke(app, args).exit_code == 0
    alone = ["train", "ensemble", "--dataset", str(dataset), "--members", "2", "--seed", "5", "--threads", "1"]
    assert runner.invoke(app, [*alone, "--out", str(tmp_path / "alone"), *TINY]).exit_code == 0
    assert _equal(_tensors(out / "s5" / "ensemble.safetensors"), _tensors(tmp_path / "alone" / "ensemble.safetensors"))
