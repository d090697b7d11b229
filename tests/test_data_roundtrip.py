"""Generate → MCAP → load: the arrays are what the simulator produced, and replaying them reproduces it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fakes import generate_cfg

from crowdlens.config import EvalConfig, GenerateConfig, PipelineConfig, SimConfig, SimulateConfig, to_json
from crowdlens.data.generate import generate_dataset, simulate
from crowdlens.data.loader import EPISODE_FILE_STRIDE, _decode_steps_runtime, decode_steps, load_dataset, read_info
from crowdlens.data.mcap_io import open_dataset, read_topic
from crowdlens.data.schema import EVENT_CODES, OUTCOME_OF_EVENT, TRANSITION_TOPIC, message_classes
from crowdlens.data.wire import Packed, decode_flat
from crowdlens.seeding import episode_seeds
from crowdlens.sim.actions import action_velocities
from crowdlens.sim.dynamics import Event
from crowdlens.sim.env import CrowdEnv

F32 = np.float32


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """20 episodes on disk plus the records the simulator produced for the same seeds."""
    cfg = generate_cfg(episodes=20, seed=7, viz_topics=False)
    path = tmp_path_factory.mktemp("data") / "circle4.mcap"
    report = generate_dataset(path, cfg)
    records = simulate(cfg, episode_seeds(cfg.seed, cfg.episodes))
    return cfg, path, report, records


def _rows(arrays, seed):
    return np.flatnonzero(arrays.episode == seed)


def test_loaded_arrays_equal_the_simulator_records(dataset):
    cfg, path, report, records = dataset
    arrays = load_dataset(path).transitions
    assert len(arrays) == sum(r.length for r in records) == report.transitions
    assert arrays.dt == cfg.sim.dt
    for record in records:
        rows = _rows(arrays, record.episode_seed)
        assert len(rows) == record.length
        np.testing.assert_array_equal(arrays.step[rows], np.arange(record.length))
        np.testing.assert_array_equal(arrays.robot[rows], record.robot[:-1].astype(F32))
        np.testing.assert_array_equal(arrays.next_robot[rows], record.robot[1:].astype(F32))
        np.testing.assert_array_equal(arrays.humans[rows], record.humans[:-1].astype(F32))
        np.testing.assert_array_equal(arrays.next_humans[rows], record.humans[1:].astype(F32))
        assert arrays.human_mask[rows].all() and arrays.next_human_mask[rows].all()
        np.testing.assert_array_equal(arrays.action[rows], record.actions)
        np.testing.assert_array_equal(arrays.reward[rows], record.rewards.astype(F32))
        terminal = np.zeros(record.length, dtype=bool)
        timeout = np.zeros(record.length, dtype=bool)
        (terminal if record.outcome != "timeout" else timeout)[-1] = True
        np.testing.assert_array_equal(arrays.terminal[rows], terminal)
        np.testing.assert_array_equal(arrays.timeout[rows], timeout)
    assert arrays.action.min() >= 0 and arrays.action.max() < 81
    assert arrays.robot.dtype == F32 and arrays.action.dtype == np.int64 and arrays.episode.dtype == np.int64


def test_replaying_recorded_actions_reproduces_the_recorded_states(dataset):
    cfg, path, _, records = dataset
    arrays = load_dataset(path).transitions
    for record in records[:6]:
        rows = _rows(arrays, record.episode_seed)
        env = CrowdEnv(cfg.sim)
        obs = env.reset([record.episode_seed])
        np.testing.assert_array_equal(obs.robot[0].astype(F32), arrays.robot[rows[0]])
        for row in rows:
            velocity = action_velocities(arrays.action[row : row + 1], obs.robot[:, 7])
            obs, result = env.step(velocity)
            np.testing.assert_array_equal(obs.robot[0].astype(F32), arrays.next_robot[row])
            np.testing.assert_array_equal(obs.humans[0].astype(F32), arrays.next_humans[row])
            assert np.float32(result.reward[0]) == arrays.reward[row]
            assert bool(result.terminated[0]) == arrays.terminal[row]
        assert env.done.all()


def test_metadata_carries_the_config_counts_and_hash(dataset):
    cfg, path, report, _ = dataset
    info = read_info(path)
    assert info.generate_config() == cfg
    assert info.metadata["config"] == to_json(cfg)
    assert info.episodes == 20 and info.transitions == report.transitions
    assert info.content_sha256 == report.content_sha256 and info.file_sha256 == report.file_sha256
    assert info.schema_version == 1 and info.metadata["seed"] == "7"
    assert cfg.sim.human_action_quantization  # the demonstration default (paper §V.B)
    assert "/" not in "".join(v for k, v in info.metadata.items() if k not in ("config", "action_table"))


def test_event_codes_match_the_simulator():
    assert EVENT_CODES == {e.name.lower(): int(e) for e in Event}
    assert OUTCOME_OF_EVENT == {
        int(Event.GOAL): "success",
        int(Event.COLLISION): "collision",
        int(Event.TIMEOUT): "timeout",
    }


def test_several_files_are_padded_masked_and_keep_unique_episode_ids(dataset, tmp_path):
    _, path, _, _ = dataset
    other = tmp_path / "circle2.mcap"
    generate_dataset(other, generate_cfg(episodes=4, seed=7, n_humans=2, viz_topics=False))
    both = load_dataset([other, path])
    arrays = both.transitions
    first = read_info(other).transitions
    assert arrays.humans.shape[1:] == (4, 5)
    assert not arrays.human_mask[:first, 2:].any() and arrays.human_mask[:first, :2].all()
    assert (arrays.humans[:first, 2:] == 0).all() and arrays.human_mask[first:].all()
    # both files use seeds 7..: the second file's ids are offset, the first keeps its seeds
    assert set(arrays.episode[:first].tolist()) == set(range(7, 11))
    assert set((arrays.episode[first:] - EPISODE_FILE_STRIDE).tolist()) == set(range(7, 27))
    assert [f.path for f in both.files] == [other, path]
    assert set(both.inputs) == {"circle2.mcap", "circle4.mcap"}


def test_timeouts_are_truncations_not_terminals(tmp_path):
    cfg = GenerateConfig(sim=dataclasses.replace(generate_cfg().sim, time_limit=1.0), episodes=6, viz_topics=False)
    path = tmp_path / "short.mcap"
    generate_dataset(path, cfg)
    arrays = load_dataset(path).transitions
    assert len(arrays) == 6 * 4 and arrays.timeout.sum() == 6 and not arrays.terminal.any()
    np.testing.assert_array_equal(np.flatnonzero(arrays.timeout), np.arange(3, 24, 4))


def test_vectorized_decoder_matches_the_protobuf_runtime(dataset):
    _, path, _, _ = dataset
    with open_dataset(path) as ds:
        fast = decode_steps(ds)
        slow = _decode_steps_runtime(ds.path, read_topic(ds, TRANSITION_TOPIC).payloads())
    for name in fast.__dataclass_fields__:
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name


def test_decoder_handles_reordered_and_unknown_fields_and_defers_unpacked_ones():
    transition = message_classes().transition
    fields = {1: "uint", 4: "packed_float", 7: "sint", 9: "double", 10: "bool"}
    a = transition(episode_id=300, robot=[1.5, -2.0], action=-1, reward=-0.25).SerializeToString()
    b = transition(episode_id=2, action=80, terminated=True).SerializeToString()
    # the same fields in reverse order plus an unknown varint field 99 and an unknown LEN field 98
    reordered = bytes.fromhex("980601") + b"\x92\x06\x03abc" + transition(reward=3.0).SerializeToString()
    reordered += transition(robot=[7.0]).SerializeToString() + transition(episode_id=5).SerializeToString()
    data = a + b + reordered
    starts = np.array([0, len(a), len(a) + len(b)])
    ends = np.array([len(a), len(a) + len(b), len(data)])
    out = decode_flat(data, starts, ends, fields)
    assert out is not None
    assert out[1].tolist() == [300, 2, 5] and out[7].tolist() == [-1, 80, 0] and out[10].tolist() == [False, True, False]
    assert out[9].tolist() == [-0.25, 0.0, 3.0]
    robot = out[4]
    assert isinstance(robot, Packed) and robot.values.tolist() == [1.5, -2.0, 7.0] and robot.counts.tolist() == [2, 0, 1]
    unpacked = bytes([0x25]) + np.float32(1.0).tobytes()  # field 4 as a single fixed32: legal, left to the runtime
    assert decode_flat(unpacked, np.array([0]), np.array([len(unpacked)]), fields) is None


def test_one_environment_default_for_every_command():
    # The paper's environment (human actions quantized, §V.B) is the default of generation,
    # evaluation, simulate and the protocol alike; a flag still turns quantization off.
    assert SimConfig().human_action_quantization
    assert GenerateConfig().sim == EvalConfig().sim == SimulateConfig().sim == PipelineConfig().eval.sim == SimConfig()
    assert not generate_cfg(human_action_quantization=False).sim.human_action_quantization
