"""Viewer topics of a dataset: Foxglove messages that Foxglove draws and Rerun imports as archetypes.

Only schemas with a Rerun importer are used (Rerun 0.41: PointCloud → Points3D, PosesInFrame →
InstancePoses3D, Log → TextLog), so ``rerun mcap convert`` of a dataset passes ``rerun rrd
verify`` and holds no undecoded struct. (A ``foxglove.SceneUpdate`` of spheres and arrows,
written before, has no Rerun importer: it came out as a raw struct.)

The per-step messages (``/viz/agents`` PointCloud, ``/viz/velocities`` PosesInFrame) are encoded
by *patching* a serialized template: the protobuf runtime serializes one message whose varying
fields hold unique sentinel values, and every step's message is that byte string with the
sentinels' fixed-width payloads (doubles, the packed point bytes) overwritten, for a whole
episode in a few numpy operations. Building each message with the runtime costs tens of µs
(a second for 500 episodes); patching costs about 1 µs. Every fixed-width field stays present on
the wire even when its value is 0, which is valid protobuf (decoders accept an explicit
default). ``tests/test_data_viewer.py`` checks the bytes against runtime-built messages.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdlens.data.schema import WORLD_FRAME
from crowdlens.sim.observe import HUMAN_FIELDS, position

ROBOT_RGBA = (1.0, 0.55, 0.0, 1.0)
HUMAN_RGBA = (0.2, 0.45, 0.9, 0.9)
STATIC_HUMAN_RGBA = (0.55, 0.55, 0.55, 0.9)
ROBOT_GOAL_RGBA = (0.1, 0.8, 0.2, 1.0)
HUMAN_GOAL_RGBA = (0.4, 0.6, 1.0, 0.6)
POINT_STRIDE = 16
"""PointCloud rows: x, y, z float32 (m) then red, green, blue, alpha uint8."""
LOG_LEVELS = {"success": 2, "timeout": 3, "collision": 4}
"""foxglove.Log levels of the episode-end messages: INFO, WARNING, ERROR."""


def _sentinel(k: int) -> float:
    """A double with a bit pattern that cannot occur by accident in a template (~1e308, unique k)."""
    return float(struct.unpack("<d", struct.pack("<Q", 0x7FE1_2345_0000_0000 + k))[0])


def _point_fields() -> list[Any]:
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField

    float32, uint8 = PackedElementField.FLOAT32, PackedElementField.UINT8
    layout = [("x", 0, float32), ("y", 4, float32), ("z", 8, float32)]
    layout += [("red", 12, uint8), ("green", 13, uint8), ("blue", 14, uint8), ("alpha", 15, uint8)]
    return [PackedElementField(name=name, offset=offset, type=kind) for name, offset, kind in layout]


def _timestamp_fields(log_times_ns: NDArray[np.int64]) -> list[bytes]:
    """Field 1 (``timestamp``) of a PointCloud or PosesInFrame, serialized on its own, for each time (ns).

    Serialized protobuf messages concatenate as a merge, so appending one of these to a
    message that lacks a timestamp gives the message with that timestamp (both schemas number
    their timestamp 1).
    """
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    msg = PointCloud()
    stamp = msg.timestamp
    out = []
    for seconds, nanos in zip(*np.divmod(np.asarray(log_times_ns, dtype=np.int64), 1_000_000_000), strict=True):
        stamp.seconds, stamp.nanos = int(seconds), int(nanos)
        out.append(msg.SerializeToString())
    return out


@dataclass(frozen=True, slots=True)
class _Template:
    """A serialized message and, for each patched double, the byte offset of its payload."""

    data: NDArray[np.uint8]
    double_offsets: NDArray[np.int64]
    blob_offset: int = -1
    blob_length: int = 0

    def fill(self, doubles: NDArray[np.float64], blob: NDArray[np.uint8] | None = None) -> list[bytes]:
        """One message per row: (T, F) doubles in template order, optional (T, blob_length) bytes."""
        rows = np.repeat(self.data[None, :], doubles.shape[0], axis=0)  # (T, L)
        index = (self.double_offsets[:, None] + np.arange(8)).ravel()  # (F·8,) byte positions
        rows[:, index] = np.ascontiguousarray(doubles, dtype="<f8").view(np.uint8)
        if blob is not None:
            rows[:, self.blob_offset : self.blob_offset + self.blob_length] = blob
        buffer, length = rows.tobytes(), rows.shape[1]
        return [buffer[i : i + length] for i in range(0, len(buffer), length)]


def _locate(serialized: bytes, n_sentinels: int) -> NDArray[np.int64]:
    offsets = []
    for k in range(n_sentinels):
        pattern = struct.pack("<d", _sentinel(k))
        at = serialized.find(pattern)
        if at < 0 or serialized.find(pattern, at + 1) >= 0:
            raise AssertionError(f"template sentinel {k} not found exactly once")
        offsets.append(at)
    return np.asarray(offsets, dtype=np.int64)


POSE_DOUBLES = 4  # position x, y; orientation z, w (a rotation about z)


@functools.cache
def _poses_template(n_agents: int) -> _Template:
    """PosesInFrame in the world frame with one pose per agent, without its timestamp (appended per message)."""
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    msg = PosesInFrame(frame_id=WORLD_FRAME)
    counter = iter(range(1 << 20))
    for _ in range(n_agents):
        pose = msg.poses.add()
        pose.position.x, pose.position.y = _sentinel(next(counter)), _sentinel(next(counter))
        pose.orientation.z, pose.orientation.w = _sentinel(next(counter)), _sentinel(next(counter))
    serialized = msg.SerializeToString()
    return _Template(data=np.frombuffer(serialized, dtype=np.uint8).copy(), double_offsets=_locate(serialized, n_agents * POSE_DOUBLES))


@functools.cache
def _point_cloud_template(n_points: int) -> _Template:
    """PointCloud in the world frame without its timestamp (appended per message)."""
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    blob = bytes((i * 37 + 11) % 251 for i in range(n_points * POINT_STRIDE))
    msg = PointCloud(frame_id=WORLD_FRAME, point_stride=POINT_STRIDE, fields=_point_fields(), data=blob)
    # An explicit (empty) position: proto3 drops a sub-message whose fields are all default, and
    # Rerun's importer then reads the pose's translation as null (``rerun rrd verify`` fails).
    msg.pose.position.SetInParent()
    msg.pose.orientation.w = 1.0
    serialized = msg.SerializeToString()
    at = serialized.find(blob)
    if n_points and (at < 0 or serialized.find(blob, at + 1) >= 0):
        raise AssertionError("point cloud template blob not found exactly once")
    return _Template(
        data=np.frombuffer(serialized, dtype=np.uint8).copy(),
        double_offsets=np.zeros(0, dtype=np.int64),
        blob_offset=at,
        blob_length=len(blob),
    )


def _agent_colors(human_static: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(A, 4) RGBA in [0, 1]: the robot, then each human."""
    humans = np.where(human_static[:, None], STATIC_HUMAN_RGBA, HUMAN_RGBA)
    return np.concatenate([np.asarray(ROBOT_RGBA)[None, :], humans.reshape(-1, 4)], axis=0)


def _points_blob(xy: NDArray[np.float64], rgba: NDArray[np.float64]) -> NDArray[np.uint8]:
    """(T, P, 2) positions and (P, 4) colours → (T, P·16) PointCloud bytes."""
    steps, points = xy.shape[:2]
    rows = np.zeros((steps, points), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    rows["xyz"][..., :2] = xy
    rows["rgba"] = np.round(np.asarray(rgba) * 255).astype(np.uint8)
    return rows.view(np.uint8).reshape(steps, points * POINT_STRIDE)


def agents_point_clouds(
    robot: NDArray[np.float64],
    humans: NDArray[np.float64],
    human_static: NDArray[np.bool_],
    log_times_ns: NDArray[np.int64],
) -> list[bytes]:
    """``/viz/agents``: one foxglove.PointCloud per step, robot first (world frame, z = 0).

    Args:
        robot: (T, 9) robot states (m, m/s).
        humans: (T, N, 5) humans' observable states.
        human_static: (N,) static humans (drawn grey).
        log_times_ns: (T,) the messages' timestamps (ns).
    """
    xy = np.concatenate([position(robot)[:, None], position(humans)], axis=1)  # (T, A, 2)
    template = _point_cloud_template(xy.shape[1])
    payloads = template.fill(np.zeros((xy.shape[0], 0)), _points_blob(xy, _agent_colors(human_static)))
    return [p + stamp for p, stamp in zip(payloads, _timestamp_fields(log_times_ns), strict=True)]


def goals_point_cloud(robot_goal: NDArray[np.float64], human_goals: NDArray[np.float64], log_time_ns: int) -> bytes:
    """``/viz/goals``: the robot's goal (green) and the humans' hidden goals, once per episode."""
    xy = np.concatenate([robot_goal[None, :], human_goals], axis=0)[None]  # (1, 1 + N, 2)
    rgba = np.asarray([ROBOT_GOAL_RGBA] + [HUMAN_GOAL_RGBA] * human_goals.shape[0])
    template = _point_cloud_template(xy.shape[1])
    return template.fill(np.zeros((1, 0)), _points_blob(xy, rgba))[0] + _timestamp_fields(np.array([log_time_ns]))[0]


def velocity_poses(robot: NDArray[np.float64], humans: NDArray[np.float64], log_times_ns: NDArray[np.int64]) -> list[bytes]:
    """``/viz/velocities``: one foxglove.PosesInFrame per step, a pose per agent heading along its velocity.

    Foxglove draws each pose as an arrow; Rerun imports them as ``InstancePoses3D``. The speed
    is not encoded (a pose has no length); an agent at rest points along +x.

    Args:
        robot: (T, 9) robot states (m, m/s).
        humans: (T, N, 5) humans' observable states.
        log_times_ns: (T,) the messages' timestamps (ns).
    """
    states = np.concatenate([robot[:, None, : len(HUMAN_FIELDS)], humans], axis=1)  # (T, A, 5): px, py, vx, vy, radius
    steps = states.shape[0]
    half_heading = 0.5 * np.arctan2(states[..., 3], states[..., 2])  # quaternion about z: (0, 0, sin θ/2, cos θ/2)
    doubles = np.stack([states[..., 0], states[..., 1], np.sin(half_heading), np.cos(half_heading)], axis=-1)  # (T, A, 4)
    payloads = _poses_template(states.shape[1]).fill(doubles.reshape(steps, -1))
    return [p + stamp for p, stamp in zip(payloads, _timestamp_fields(log_times_ns), strict=True)]


def episode_log(message: str, outcome: str, log_time_ns: int) -> bytes:
    """``/viz/events``: a foxglove.Log line at an episode's end."""
    from foxglove_schemas_protobuf.Log_pb2 import Log

    msg = Log(level=LOG_LEVELS[outcome], message=message, name="crowdlens")  # type: ignore[arg-type]
    msg.timestamp.FromNanoseconds(log_time_ns)
    payload: bytes = msg.SerializeToString()  # protobuf ships no type information
    return payload


def viewer_message_classes() -> dict[str, Any]:
    """Topic suffix → foxglove message class, for schema registration."""
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    return {"PointCloud": PointCloud, "PosesInFrame": PosesInFrame, "Log": Log}
