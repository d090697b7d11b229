"""Viewer topics: the patched Foxglove messages are what the protobuf runtime builds, and Rerun reads the file."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fakes import generate_cfg

from crowdlens.data import viewer
from crowdlens.data.generate import generate_dataset, simulate
from crowdlens.data.schema import TRANSITION_TOPIC, VIZ_AGENTS_TOPIC, WORLD_FRAME
from crowdlens.seeding import episode_seeds


@pytest.fixture(scope="module")
def record():
    cfg = generate_cfg(episodes=1, seed=3, scenario="static")
    return simulate(cfg, episode_seeds(cfg.seed, cfg.episodes))[0]


def _expected_poses(robot, humans, time_ns):
    """The PosesInFrame of one step, built field by field with the runtime."""
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    msg = PosesInFrame(frame_id=WORLD_FRAME)
    msg.timestamp.FromNanoseconds(int(time_ns))
    for px, py, vx, vy, _ in np.concatenate([robot[None, 0:5], humans]):
        pose = msg.poses.add()
        heading = np.arctan2(vy, vx)
        pose.position.x, pose.position.y = px, py
        pose.orientation.z, pose.orientation.w = np.sin(heading / 2), np.cos(heading / 2)
    return msg


def test_patched_velocity_poses_equal_runtime_built_ones(record):
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    times = 7 + 250_000_000 * np.arange(record.length + 1, dtype=np.int64)
    payloads = viewer.velocity_poses(record.robot, record.humans, times)
    assert len(payloads) == record.length + 1
    for t in (0, 1, record.length):
        assert PosesInFrame.FromString(payloads[t]) == _expected_poses(record.robot[t], record.humans[t], times[t])


def test_patched_point_clouds_hold_the_agents(record):
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    times = 1_000 + 250_000_000 * np.arange(record.length + 1, dtype=np.int64)
    payloads = viewer.agents_point_clouds(record.robot, record.humans, record.human_static, times)
    for t in (0, record.length):
        msg = PointCloud.FromString(payloads[t])
        assert msg.frame_id == WORLD_FRAME and msg.point_stride == viewer.POINT_STRIDE
        assert msg.timestamp.ToNanoseconds() == times[t]
        rows = np.frombuffer(msg.data, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
        expected = np.concatenate([record.robot[t, None, 0:2], record.humans[t, :, 0:2]]).astype(np.float32)
        np.testing.assert_array_equal(rows["xyz"][:, :2], expected)
        assert (rows["xyz"][:, 2] == 0).all() and tuple(rows["rgba"][0]) == (255, 140, 0, 255)
        assert [f.name for f in msg.fields] == ["x", "y", "z", "red", "green", "blue", "alpha"]
        assert msg.pose.HasField("position")  # explicit, or Rerun imports a null translation


def test_rerun_reads_the_dataset(tmp_path):
    rr = pytest.importorskip("rerun")
    path = tmp_path / "viz.mcap"
    cfg = generate_cfg(episodes=3, seed=0)
    generate_dataset(path, cfg)
    records = simulate(cfg, episode_seeds(cfg.seed, cfg.episodes))
    reader = rr.chunk.McapReader(path, timeline_type="duration_ns")
    counts = {c.topic: c.message_count for c in reader.info().channels}
    steps = sum(r.length + 1 for r in records)
    assert counts[TRANSITION_TOPIC] == counts[VIZ_AGENTS_TOPIC] == steps
    table = reader.stream().collect().reader(index="message_log_time").to_arrow_table()
    columns = set(table.column_names)
    assert {
        f"{TRANSITION_TOPIC}:crowdlens.v1.Transition:message",
        f"{VIZ_AGENTS_TOPIC}:Points3D:positions",
        "/viz/events:TextLog:text",
        "/__mcap_metadata:crowdlens.dataset",
    } <= columns
    # the first rows are episode 0's steps: transitions and points agree with the simulator
    transitions = table.column(f"{TRANSITION_TOPIC}:crowdlens.v1.Transition:message").to_pylist()
    points = table.column(f"{VIZ_AGENTS_TOPIC}:Points3D:positions").to_pylist()
    first = records[0]
    for t in range(first.length + 1):
        (msg,) = transitions[t]
        assert msg["episode_id"] == first.episode_seed and msg["step"] == t
        np.testing.assert_array_equal(np.asarray(msg["robot"], dtype=np.float32), first.robot[t].astype(np.float32))
        xyz = np.asarray(points[t], dtype=np.float32)
        np.testing.assert_array_equal(xyz[0, :2], first.robot[t, 0:2].astype(np.float32))
    texts = [cell for cell in table.column("/viz/events:TextLog:text").to_pylist() if cell]
    assert len(texts) == 3 and texts[0][0].startswith("episode 0: ")


@pytest.mark.parametrize("viz_topics", [True, False])
def test_rerun_converts_the_dataset_into_a_recording_that_verifies(tmp_path, viz_topics: bool):
    # The rerun CLI ships in the rerun-sdk wheel, beside this interpreter.
    rerun = Path(sys.executable).with_name("rerun")
    path, rrd = tmp_path / "d.mcap", tmp_path / "d.rrd"
    generate_dataset(path, dataclasses.replace(generate_cfg(episodes=2, seed=1, scenario="static"), viz_topics=viz_topics))
    subprocess.run([rerun, "mcap", "convert", path, "-o", rrd], check=True, capture_output=True, timeout=120)
    verify = subprocess.run([rerun, "rrd", "verify", rrd], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    listing = subprocess.run([rerun, "rrd", "print", rrd], check=True, capture_output=True, text=True, timeout=120).stdout
    viz = [line for line in listing.splitlines() if " - /viz/" in line and "McapChannel" not in line]
    assert len(viz) == (4 if viz_topics else 0)
    assert not any("foxglove." in line for line in viz)  # every viewer topic became Rerun archetypes, none a raw struct
    if viz_topics:
        assert any("/viz/velocities - data columns: [CoordinateFrame:frame InstancePoses3D:" in line for line in viz)
