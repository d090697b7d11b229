"""``crowdlens data export``: Minari and d3rlpy get the same transitions (optional extras)."""

from __future__ import annotations

import dataclasses
import importlib
import json

import numpy as np
import pytest
from fakes import file_size_limit, generate_cfg
from typer.testing import CliRunner

from crowdlens.cli import app
from crowdlens.config import GenerateConfig
from crowdlens.data.export import d3rlpy_arrays, export_minari, split_episodes
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import load_transitions
from crowdlens.errors import CrowdlensError
from crowdlens.locks import owned_path
from crowdlens.sim.observe import EGO_DIM, ego_rows, observation_array

runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """8 episodes, half of them cut by a short time limit so both flags occur."""
    sim = dataclasses.replace(generate_cfg().sim, time_limit=9.0, n_humans=3)
    path = tmp_path_factory.mktemp("export") / "mixed.mcap"
    generate_dataset(path, GenerateConfig(sim=sim, episodes=8, viz_topics=False))
    arrays = load_transitions(path)
    assert arrays.timeout.any() and arrays.terminal.any()
    return path, arrays


def test_observations_are_ego_rows_or_the_joint_state(dataset):
    _, arrays = dataset
    ego = observation_array(arrays.robot, arrays.humans, "ego", arrays.human_mask)
    assert ego.shape == (len(arrays), 3, EGO_DIM) and ego.dtype == np.float32
    np.testing.assert_allclose(ego[:, 0], ego_rows(arrays.robot, arrays.humans)[:, 0], rtol=1e-6)
    joint = observation_array(arrays.robot, arrays.humans, "joint", arrays.human_mask)
    np.testing.assert_array_equal(joint[:, :9], arrays.robot)
    np.testing.assert_array_equal(joint[:, 9:].reshape(-1, 3, 5), arrays.humans)
    mask = arrays.human_mask.copy()
    mask[:, 2] = False  # a padding human gives zero features
    assert (observation_array(arrays.robot, arrays.humans, "ego", mask)[:, 2] == 0).all()


def test_d3rlpy_arrays_keep_every_transition_of_timed_out_episodes(dataset):
    _, arrays = dataset
    episodes = split_episodes(arrays, "joint")
    flat = d3rlpy_arrays(episodes)
    timed_out = sum(1 for t in episodes.truncations if t[-1])
    assert len(flat["observations"]) == len(arrays) + timed_out
    assert flat["timeouts"].sum() == timed_out and flat["terminals"].sum() == len(episodes.ids) - timed_out
    assert (flat["timeouts"] * flat["terminals"] == 0).all()


def test_missing_extra_is_one_line(dataset, tmp_path, monkeypatch):
    path, _ = dataset
    real_import_module = importlib.import_module

    def no_optional(name, *args, **kwargs):  # type: ignore[no-untyped-def]
        if name.split(".")[0] in ("minari", "d3rlpy"):
            raise ImportError(name)
        return real_import_module(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", no_optional)
    for fmt in ("minari", "d3rlpy"):
        result = runner.invoke(app, ["data", "export", str(path), "--format", fmt, "--out", str(tmp_path)])
        assert result.exit_code == 2
        assert f"crowdlens[{fmt}]" in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize("observation", ["ego", "joint"])
def test_minari_export_round_trips_and_recovers_the_env(dataset, tmp_path, monkeypatch, observation):
    minari = pytest.importorskip("minari")
    path, arrays = dataset
    args = ["data", "export", str(path), "--format", "minari", "--out", str(tmp_path), "--observation", observation, "--json"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert (report["dataset_id"], report["env_id"], report["episodes"]) == ("crowdlens/mixed-v0", "crowdlens/CrowdNav-v0", 8)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    loaded = minari.load_dataset("crowdlens/mixed-v0")
    episodes = list(loaded.iterate_episodes())
    assert loaded.total_episodes == len(episodes) == 8 and loaded.total_steps == len(arrays)
    expected = split_episodes(arrays, observation)
    for got, obs, actions, trunc in zip(episodes, expected.observations, expected.actions, expected.truncations, strict=True):
        np.testing.assert_array_equal(got.observations, obs)
        np.testing.assert_array_equal(got.actions, actions)
        assert got.truncations[-1] == trunc[-1] and got.terminations[-1] != trunc[-1]

    env = loaded.recover_environment()
    assert env.observation_space == loaded.observation_space and env.action_space == loaded.action_space
    assert env.unwrapped.cfg.time_limit == 9.0  # the dataset's own simulator config, not the default
    # Replaying an episode's actions from its seed reproduces its observations and rewards.
    first = episodes[0]
    obs, _ = env.reset(seed=expected.seeds[0])
    np.testing.assert_allclose(obs, first.observations[0], atol=1e-5)
    for t, action in enumerate(first.actions):
        obs, reward, terminated, truncated, _ = env.step(int(action))
        np.testing.assert_allclose(obs, first.observations[t + 1], atol=1e-5)
        assert reward == pytest.approx(float(first.rewards[t]), abs=1e-6)
    assert (terminated, truncated) == (bool(first.terminations[-1]), bool(first.truncations[-1]))

    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "exists" in again.output


def test_minari_export_takes_a_relative_out_directory(dataset, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    path, _ = dataset
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["data", "export", str(path), "--format", "minari", "--out", "exports", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["path"] == "exports/crowdlens/mixed-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "exports"))
    assert minari.load_dataset("crowdlens/mixed-v0").total_episodes == 8
    assert [p.name for p in (tmp_path / "exports").iterdir()] == ["crowdlens"]  # no staging directory left behind


def test_a_minari_export_holds_its_dataset_and_a_failed_one_leaves_no_directory(dataset, tmp_path):
    pytest.importorskip("minari")
    path, _ = dataset
    out = tmp_path / "exports"
    with owned_path(out / "crowdlens" / "mixed-v0"):  # another live export of the same id
        with pytest.raises(CrowdlensError, match="in use by another crowdlens run"):
            export_minari(path, out)
    assert not out.exists()
    # A full disk fails Minari's write the way a file-size limit does: neither the staging directory nor the
    # directories made for the dataset stay (an interrupted export unwinds the same way).
    with file_size_limit(1_000), pytest.raises(OSError):
        export_minari(path, out)
    assert not out.exists()
    assert export_minari(path, out).path == out / "crowdlens" / "mixed-v0"
    assert sorted(p.name for p in (out / "crowdlens").iterdir()) == ["mixed-v0", "namespace_metadata.json"]


def test_d3rlpy_export_round_trips(dataset, tmp_path):
    d3rlpy = pytest.importorskip("d3rlpy")
    path, arrays = dataset
    result = runner.invoke(app, ["data", "export", str(path), "--format", "d3rlpy", "--out", str(tmp_path), "--observation", "joint"])
    assert result.exit_code == 0, result.output
    with open(tmp_path / "mixed.h5", "rb") as f:
        buffer = d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())
    assert len(buffer.episodes) == 8 and buffer.transition_count == len(arrays)
    first = buffer.episodes[0]
    rows = arrays.episode == arrays.episode[0]
    np.testing.assert_array_equal(
        first.observations[: rows.sum()], observation_array(arrays.robot, arrays.humans, "joint", arrays.human_mask)[rows]
    )
    np.testing.assert_array_equal(first.actions[: rows.sum(), 0], arrays.action[rows])
    exported = (tmp_path / "mixed.h5").read_bytes()
    again = runner.invoke(app, ["data", "export", str(path), "--format", "d3rlpy", "--out", str(tmp_path)])
    assert again.exit_code == 2 and "mixed.h5 already exists; choose another --out or remove it" in again.output
    assert (tmp_path / "mixed.h5").read_bytes() == exported
