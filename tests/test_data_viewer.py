"""Viewer topics: the patched Foxglove messages are what the protobuf runtime builds, and Rerun reads the file."""

from __future__ import annotations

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


def _expected_scene(robot, humans, static):
    """The SceneUpdate of one step, built field by field with the runtime."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    entity = update.entities.add(frame_id=WORLD_FRAME, id="agents")
    states = np.concatenate([robot[None, 0:5], humans])
    colors = [viewer.ROBOT_RGBA] + [viewer.STATIC_HUMAN_RGBA if s else viewer.HUMAN_RGBA for s in static]
    for (px, py, _, _, radius), rgba in zip(states, colors, strict=True):
        sphere = entity.spheres.add()
        sphere.pose.position.x, sphere.pose.position.y, sphere.pose.orientation.w = px, py, 1.0
        sphere.size.x = sphere.size.y = sphere.size.z = 2 * radius
        sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = rgba
    for (px, py, vx, vy, _), rgba in zip(states, colors, strict=True):
        arrow = entity.arrows.add(shaft_diameter=viewer.ARROW_SHAFT_DIAMETER, head_diameter=viewer.ARROW_HEAD_DIAMETER)
        heading = np.arctan2(vy, vx)
        arrow.pose.position.x, arrow.pose.position.y = px, py
        arrow.pose.orientation.z, arrow.pose.orientation.w = np.sin(heading / 2), np.cos(heading / 2)
        arrow.shaft_length = np.hypot(vx, vy)
        arrow.head_length = min(viewer.ARROW_HEAD_LENGTH, np.hypot(vx, vy))
        arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a = rgba
    return update


def test_patched_scene_updates_equal_runtime_built_ones(record):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    payloads = viewer.scene_updates(record.robot, record.humans, record.human_static)
    assert len(payloads) == record.length + 1
    assert record.human_static.any()  # the static scenario shows the grey colour too
    for t in (0, 1, record.length):
        got = SceneUpdate.FromString(payloads[t])
        assert got == _expected_scene(record.robot[t], record.humans[t], record.human_static)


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
