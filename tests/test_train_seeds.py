"""``train policy|ensemble --seeds``: one training per seed as if alone, resumable, refusing finished seeds made otherwise;
``train ensemble --policy`` and the protocol's ensembles, which reuse their seed's policy."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from fakes import generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.config import PipelineConfig
from crowdlens.data.generate import generate_dataset
from crowdlens.experiments.pipeline import Pipeline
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


def test_an_ensemble_reuses_a_policy_given_with_policy(dataset, tmp_path):
    policy = tmp_path / "policy"
    trained = runner.invoke(
        app, ["train", "policy", "--dataset", str(dataset), "--seed", "2", "--threads", "1", "--out", str(policy), *TINY]
    )
    assert trained.exit_code == 0, trained.output
    base = ["train", "ensemble", "--dataset", str(dataset), "--members", "2", "--policy", str(policy / "policy.safetensors")]
    made = runner.invoke(app, [*base, "--seed", "9", "--threads", "1", "--out", str(tmp_path / "ens"), *TINY])
    assert made.exit_code == 0, made.output
    ours = _tensors(tmp_path / "ens" / "ensemble.safetensors")
    assert all(torch.equal(ours[name.replace("q.", "member0.", 1)], t) for name, t in _tensors(policy / "policy.safetensors").items())
    assert [m["seed"] for m in read_checkpoint(tmp_path / "ens" / "ensemble.safetensors").meta["members"]] == [2, 9]
    # one policy cannot open several ensembles: refused in one line before any training
    refused = runner.invoke(app, [*base, "--seeds", "9,20", "--out", str(tmp_path / "many"), *TINY])
    assert refused.exit_code == 2 and "drop --policy or --seeds" in refused.stderr and not (tmp_path / "many").exists()


def test_the_paper_protocols_ensembles_reuse_their_seeds_policy_and_share_no_member(tmp_path):
    tasks = {task.name: task for task in Pipeline(PipelineConfig(), tmp_path).tasks()}
    members = []
    for seed in range(3):
        ensemble = tasks[f"train sarl ensemble s{seed}"]
        assert f"train sarl policy s{seed}" in ensemble.deps
        assert f"--policy {tmp_path / 'models' / f's{seed}' / 'sarl' / 'policy.safetensors'}" in ensemble.command
        first = int(ensemble.command.split("--seed ")[1].split()[0])
        members.append({("policy", seed), *(("member", first + k) for k in range(3))})  # the policy + 3 trained
    assert all(len(a & b) == 0 for i, a in enumerate(members) for b in members[i + 1 :])
    assert sorted(m for group in members for kind, m in group if kind == "member") == list(range(100, 109))
    # without reuse every member trains: 4 per ensemble, still disjoint
    fresh = Pipeline(dataclasses.replace(PipelineConfig(), ensemble_reuses_policy=False), tmp_path / "fresh").tasks()
    commands = [t.command for t in fresh if t.name.startswith("train sarl ensemble")]
    assert [int(c.split("--seed ")[1].split()[0]) for c in commands] == [100, 104, 108] and not any("--policy" in c for c in commands)
