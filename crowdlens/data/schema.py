"""The crowdlens dataset format: topics, protobuf message schemas and version (see datasets/README.md).

The two crowdlens message types (package ``crowdlens.v1``) are built at run time with
``descriptor_pb2``, so neither writers nor readers need ``protoc``; every file embeds their
FileDescriptorSet, which is what Foxglove and Rerun decode them with.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from crowdlens.sim.observe import HUMAN_FIELDS, ROBOT_FIELDS

DATASET_SCHEMA_VERSION = 1
"""Bumped whenever a reader of the previous version would misread a file."""

PROTO_PACKAGE = "crowdlens.v1"
TRANSITION_SCHEMA = f"{PROTO_PACKAGE}.Transition"
EPISODE_SCHEMA = f"{PROTO_PACKAGE}.Episode"

TRANSITION_TOPIC = "/crowdlens/transition"
EPISODE_TOPIC = "/crowdlens/episode"
VIZ_AGENTS_TOPIC = "/viz/agents"
VIZ_GOALS_TOPIC = "/viz/goals"
VIZ_VELOCITIES_TOPIC = "/viz/velocities"
VIZ_EVENTS_TOPIC = "/viz/events"

METADATA_NAME = "crowdlens.dataset"
"""The one MCAP metadata record of a dataset (a str → str map, documented in datasets/README.md)."""
WORLD_FRAME = "world"
"""frame_id of every viewer message: x right, y up, metres (z = 0)."""

ROBOT_DIM = len(ROBOT_FIELDS)
HUMAN_DIM = len(HUMAN_FIELDS)
FINAL_ACTION = -1
"""Action of the message that carries an episode's final observation (no action follows it)."""

# Wire codes are part of the file format, so they are spelled out here rather than taken from
# ``crowdlens.sim.dynamics.Event`` (equal today, checked by a test; importing the sim would also
# pull numba into every reader).
EVENT_CODES: dict[str, int] = {"none": 0, "discomfort": 1, "collision": 2, "goal": 3, "timeout": 4}
"""``Event`` enum values: what happened in a step."""
EVENT_NAMES: dict[int, str] = {code: name for name, code in EVENT_CODES.items()}
ENDING_EVENTS: frozenset[int] = frozenset({EVENT_CODES["collision"], EVENT_CODES["goal"], EVENT_CODES["timeout"]})
OUTCOME_CODES: dict[str, int] = {"success": 1, "collision": 2, "timeout": 3}
"""``Outcome`` enum values (0 is proto3's unspecified default and never written)."""
OUTCOME_NAMES: dict[int, str] = {code: name for name, code in OUTCOME_CODES.items()}
OUTCOME_OF_EVENT: dict[int, str] = {
    EVENT_CODES["goal"]: "success",
    EVENT_CODES["collision"]: "collision",
    EVENT_CODES["timeout"]: "timeout",
}

# Log time layout: step t of episode k is at episode_start_k + t·dt, and the next episode starts
# EPISODE_GAP_NS after the previous one's final observation. Synthetic, so files are reproducible.
EPISODE_GAP_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class MessageClasses:
    """The generated protobuf classes of one descriptor pool."""

    transition: Any
    episode: Any


def _file_descriptor() -> Any:
    """The FileDescriptorProto of ``crowdlens/v1/dataset.proto`` (proto3)."""
    from google.protobuf import descriptor_pb2

    F = descriptor_pb2.FieldDescriptorProto
    proto = descriptor_pb2.FileDescriptorProto(name="crowdlens/v1/dataset.proto", package=PROTO_PACKAGE, syntax="proto3")

    def enum(name: str, values: list[tuple[str, int]]) -> None:
        spec = proto.enum_type.add(name=name)
        for value_name, number in values:
            spec.value.add(name=value_name, number=number)

    enum("Event", [(f"EVENT_{n.upper()}", c) for n, c in EVENT_CODES.items()])
    enum("Outcome", [("OUTCOME_UNSPECIFIED", 0)] + [(f"OUTCOME_{n.upper()}", c) for n, c in OUTCOME_CODES.items()])

    def message(name: str, fields: list[tuple[str, int, Any, bool, str]]) -> None:
        spec = proto.message_type.add(name=name)
        for field_name, number, kind, repeated, type_name in fields:
            label = F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL
            field = spec.field.add(name=field_name, number=number, type=kind, label=label)
            if type_name:
                field.type_name = type_name
            if repeated and kind not in (F.TYPE_STRING, F.TYPE_BYTES, F.TYPE_MESSAGE):
                field.options.packed = True

    # Field numbers are part of the wire format: never renumber, only append (and bump the version).
    message(
        "Transition",
        [
            ("episode_id", 1, F.TYPE_UINT64, False, ""),
            ("step", 2, F.TYPE_UINT32, False, ""),
            ("sim_time", 3, F.TYPE_DOUBLE, False, ""),
            ("robot", 4, F.TYPE_FLOAT, True, ""),
            ("humans", 5, F.TYPE_FLOAT, True, ""),
            ("n_humans", 6, F.TYPE_UINT32, False, ""),
            ("action", 7, F.TYPE_SINT32, False, ""),
            ("velocity", 8, F.TYPE_FLOAT, True, ""),
            ("reward", 9, F.TYPE_DOUBLE, False, ""),
            ("terminated", 10, F.TYPE_BOOL, False, ""),
            ("truncated", 11, F.TYPE_BOOL, False, ""),
            ("event", 12, F.TYPE_ENUM, False, f".{PROTO_PACKAGE}.Event"),
            ("d_min", 13, F.TYPE_DOUBLE, False, ""),
        ],
    )
    message(
        "Episode",
        [
            ("episode_id", 1, F.TYPE_UINT64, False, ""),
            ("seed", 2, F.TYPE_UINT64, False, ""),
            ("scenario", 3, F.TYPE_STRING, False, ""),
            ("outcome", 4, F.TYPE_ENUM, False, f".{PROTO_PACKAGE}.Outcome"),
            ("length", 5, F.TYPE_UINT32, False, ""),
            ("nav_time", 6, F.TYPE_DOUBLE, False, ""),
            ("min_separation", 7, F.TYPE_DOUBLE, False, ""),
            ("path_length", 8, F.TYPE_DOUBLE, False, ""),
            ("discomfort_steps", 9, F.TYPE_UINT32, False, ""),
            ("total_reward", 10, F.TYPE_DOUBLE, False, ""),
            ("n_humans", 11, F.TYPE_UINT32, False, ""),
            ("human_goals", 12, F.TYPE_DOUBLE, True, ""),
            ("human_v_pref", 13, F.TYPE_DOUBLE, True, ""),
            ("human_static", 14, F.TYPE_BOOL, True, ""),
        ],
    )
    return proto


@functools.cache
def message_classes() -> MessageClasses:
    """The ``crowdlens.v1`` message classes, built once per process in a private descriptor pool."""
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    return MessageClasses(
        transition=message_factory.GetMessageClass(pool.FindMessageTypeByName(TRANSITION_SCHEMA)),
        episode=message_factory.GetMessageClass(pool.FindMessageTypeByName(EPISODE_SCHEMA)),
    )
