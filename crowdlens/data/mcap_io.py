"""Writing and opening crowdlens MCAP datasets (the layout is specified in datasets/README.md).

``DatasetWriter`` turns ``EpisodeRecord``s into messages on the crowdlens and viewer topics
with synthetic log times, hashes the crowdlens payloads while writing, and closes the file
with the ``crowdlens.dataset`` metadata record. ``open_dataset`` checks a file before anyone
reads it and turns every way it can be wrong into a one-line ``CrowdlensError``.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from crowdlens import __version__
from crowdlens.data import viewer
from crowdlens.data.schema import (
    DATASET_SCHEMA_VERSION,
    EPISODE_GAP_NS,
    EPISODE_SCHEMA,
    EPISODE_TOPIC,
    FINAL_ACTION,
    METADATA_NAME,
    OUTCOME_CODES,
    TRANSITION_SCHEMA,
    TRANSITION_TOPIC,
    VIZ_AGENTS_TOPIC,
    VIZ_EVENTS_TOPIC,
    VIZ_GOALS_TOPIC,
    VIZ_VELOCITIES_TOPIC,
    message_classes,
)
from crowdlens.errors import CrowdlensError
from crowdlens.sim.observe import goal

if TYPE_CHECKING:
    from crowdlens.sim.rollout import EpisodeRecord

HASHED_TOPICS = (TRANSITION_TOPIC, EPISODE_TOPIC)
MCAP_MAGIC = b"\x89MCAP0\r\n"


def content_digest(*topic_digests: Any) -> str:
    """The content hash: sha256 of the concatenated per-topic sha256 digests (``HASHED_TOPICS`` order).

    Each topic's digest runs over its messages in file order, each as its 4-byte little-endian
    length followed by its payload; see datasets/README.md.
    """
    return hashlib.sha256(b"".join(d.digest() for d in topic_digests)).hexdigest()


METADATA_HASH_KEY = "metadata_sha256"


def metadata_digest(record: Mapping[str, str]) -> str:
    """sha256 of every other entry of the ``crowdlens.dataset`` record: the UTF-8 JSON of the
    entries sorted by key, without whitespace (datasets/README.md, "Metadata hash")."""
    body = {key: value for key, value in record.items() if key != METADATA_HASH_KEY}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()).hexdigest()


def dt_ns(dt: float) -> int:
    """A simulation step (s) in integer nanoseconds, the unit of MCAP log times."""
    return int(round(dt * 1e9))


# --------------------------------------------------------------------------- encoding


def encode_transitions(record: EpisodeRecord, episode_id: int) -> list[bytes]:
    """The T + 1 ``crowdlens.v1.Transition`` payloads of an episode: T steps, then the final observation.

    Message t (< T) holds the state at t, the action executed from it, and what that step
    returned (reward, event, terminated/truncated, d_min); message T holds the final state
    with action −1 and the episode's ending flags and event.
    """
    transition = message_classes().transition
    length, n_humans = record.length, record.n_humans
    robot = record.robot.astype(np.float32).tolist()  # float32 first: the wire type is float
    humans = record.humans.astype(np.float32).reshape(length + 1, -1).tolist()
    actions = record.actions.tolist()
    events = record.events.tolist()  # sim Event codes equal the wire codes (schema.EVENT_CODES; tested)
    velocities = record.velocities.astype(np.float32).tolist()
    rewards, d_min = record.rewards.tolist(), record.d_min.tolist()
    outcome = record.outcome
    terminated, truncated = outcome in ("success", "collision"), outcome == "timeout"
    payloads = []
    for t in range(length + 1):
        last = t == length - 1
        if t < length:
            msg = transition(
                episode_id=episode_id,
                step=t,
                sim_time=t * record.dt,
                robot=robot[t],
                humans=humans[t],
                n_humans=n_humans,
                action=actions[t],
                velocity=velocities[t],
                reward=rewards[t],
                terminated=terminated and last,
                truncated=truncated and last,
                event=events[t],
                d_min=d_min[t],
            )
        else:
            msg = transition(
                episode_id=episode_id,
                step=t,
                sim_time=t * record.dt,
                robot=robot[t],
                humans=humans[t],
                n_humans=n_humans,
                action=FINAL_ACTION,
                terminated=terminated,
                truncated=truncated,
                event=events[-1],
            )
        payloads.append(msg.SerializeToString())
    return payloads


def encode_episode(record: EpisodeRecord, episode_id: int) -> bytes:
    """The ``crowdlens.v1.Episode`` summary payload of an episode."""
    msg = message_classes().episode(
        episode_id=episode_id,
        seed=record.episode_seed,
        scenario=record.scenario,
        outcome=OUTCOME_CODES[record.outcome],
        length=record.length,
        nav_time=record.nav_time,
        min_separation=record.min_separation,
        path_length=record.path_length,
        discomfort_steps=record.discomfort_steps,
        total_reward=float(np.sum(record.rewards)),
        n_humans=record.n_humans,
        human_goals=record.human_goals.ravel().tolist(),
        human_v_pref=record.human_v_pref.tolist(),
        human_static=record.human_static.tolist(),
    )
    payload: bytes = msg.SerializeToString()  # protobuf ships no type information
    return payload


def episode_end_text(record: EpisodeRecord, episode_id: int) -> str:
    return (
        f"episode {episode_id}: {record.outcome} after {record.length} steps ({record.nav_time:.2f} s), "
        f"min separation {record.min_separation:.2f} m"
    )


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True, slots=True)
class WriteTotals:
    """What a finished writer wrote.

    Attributes:
        episodes: messages on ``/crowdlens/episode``.
        transitions: messages on ``/crowdlens/transition`` minus one final observation per episode.
        content_sha256: hex sha256 of the crowdlens payloads (datasets/README.md, "Content hash").
        metadata: the ``crowdlens.dataset`` record as written.
    """

    episodes: int
    transitions: int
    content_sha256: str
    metadata: Mapping[str, str]


class DatasetWriter:
    """Writes one dataset to a binary stream; ``finish`` closes it with the metadata record.

    The high-level call is ``write_episode``; ``add`` writes one message on a crowdlens topic
    (used by tests to build malformed files). Log times are synthetic: step t of episode k is
    at ``start_k + t·dt``, and episode k + 1 starts ``EPISODE_GAP_NS`` after episode k's final
    observation, starting from 0 for the first, so the same episodes give the same bytes.
    """

    def __init__(self, stream: IO[bytes], *, viz_topics: bool = True) -> None:
        from mcap.writer import LIBRARY_IDENTIFIER, Writer
        from mcap_protobuf.schema import register_schema

        # Defaults on purpose (zstd chunks, all indexes, statistics, chunk and summary CRCs), plus the
        # data-section CRC, so `data validate` checks every byte, also of topics a reader skips.
        self._writer = Writer(stream, enable_data_crcs=True)
        self._writer.start(profile="", library=f"crowdlens {__version__}; {LIBRARY_IDENTIFIER}")
        classes = message_classes()
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        version = {"crowdlens_schema_version": str(DATASET_SCHEMA_VERSION)}
        for topic, cls in ((TRANSITION_TOPIC, classes.transition), (EPISODE_TOPIC, classes.episode)):
            self._register(topic, register_schema(self._writer, cls), version)
        self.viz_topics = viz_topics
        if viz_topics:
            foxglove = viewer.viewer_message_classes()
            schema_ids = {name: register_schema(self._writer, cls) for name, cls in foxglove.items()}
            self._register(VIZ_AGENTS_TOPIC, schema_ids["PointCloud"], {})
            self._register(VIZ_GOALS_TOPIC, schema_ids["PointCloud"], {})
            self._register(VIZ_VELOCITIES_TOPIC, schema_ids["PosesInFrame"], {})
            self._register(VIZ_EVENTS_TOPIC, schema_ids["Log"], {})
        self._digests = {topic: hashlib.sha256() for topic in HASHED_TOPICS}
        self._next_start_ns = 0
        self._finished = False

    def _register(self, topic: str, schema_id: int, metadata: dict[str, str]) -> None:
        self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema_id, metadata)
        self._sequence[topic] = 0

    @property
    def next_start_ns(self) -> int:
        """Log time (ns) of the next episode's first step."""
        return self._next_start_ns

    def add(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """Write one message; payloads on the crowdlens topics enter the content hash."""
        digest = self._digests.get(topic)
        if digest is not None:
            digest.update(len(payload).to_bytes(4, "little"))
            digest.update(payload)
        sequence = self._sequence[topic]
        self._sequence[topic] = sequence + 1
        self._writer.add_message(self._channels[topic], log_time_ns, payload, log_time_ns, sequence)

    def end_episode(self, last_log_time_ns: int) -> None:
        """Advance the clock: the next episode starts a gap after ``last_log_time_ns``."""
        self._next_start_ns = last_log_time_ns + EPISODE_GAP_NS

    def write_episode(self, record: EpisodeRecord, episode_id: int | None = None) -> None:
        """All messages of one episode; ``episode_id`` defaults to the episode seed."""
        episode_id = record.episode_seed if episode_id is None else episode_id
        step_ns = dt_ns(record.dt)
        times = self._next_start_ns + step_ns * np.arange(record.length + 1, dtype=np.int64)
        transitions = encode_transitions(record, episode_id)
        add = self.add
        if self.viz_topics:
            robot, humans, static = record.robot, record.humans, record.human_static
            agents = viewer.agents_point_clouds(robot, humans, static, times)
            velocities = viewer.velocity_poses(robot, humans, times)
            add(
                VIZ_GOALS_TOPIC,
                viewer.goals_point_cloud(goal(robot[0]), record.human_goals, int(times[0])),
                int(times[0]),
            )
            for transition, agent, velocity, time_ns in zip(transitions, agents, velocities, times.tolist(), strict=True):
                add(TRANSITION_TOPIC, transition, time_ns)
                add(VIZ_AGENTS_TOPIC, agent, time_ns)
                add(VIZ_VELOCITIES_TOPIC, velocity, time_ns)
        else:
            for transition, time_ns in zip(transitions, times.tolist(), strict=True):
                add(TRANSITION_TOPIC, transition, time_ns)
        end_ns = int(times[-1])
        add(EPISODE_TOPIC, encode_episode(record, episode_id), end_ns)
        if self.viz_topics:
            add(
                VIZ_EVENTS_TOPIC,
                viewer.episode_log(episode_end_text(record, episode_id), record.outcome, end_ns),
                end_ns,
            )
        self.end_episode(end_ns)

    def finish(self, metadata: Mapping[str, str]) -> WriteTotals:
        """Write the ``crowdlens.dataset`` record (``metadata`` + counts + hash) and the summary.

        ``metadata`` must not set the keys the writer owns: ``schema_version``, ``episodes``,
        ``transitions``, ``content_sha256``, ``metadata_sha256``.
        """
        if self._finished:
            raise RuntimeError("finish() called twice")
        episodes = self._sequence[EPISODE_TOPIC]
        transitions = self._sequence[TRANSITION_TOPIC] - episodes
        owned = {
            "schema_version": str(DATASET_SCHEMA_VERSION),
            "episodes": str(episodes),
            "transitions": str(transitions),
            "content_sha256": content_digest(*self._digests.values()),
        }
        clash = (set(owned) | {METADATA_HASH_KEY}) & set(metadata)
        if clash:
            raise ValueError(f"metadata keys owned by the writer: {sorted(clash)}")
        record = {**owned, **metadata}
        record[METADATA_HASH_KEY] = metadata_digest(record)
        self._writer.add_metadata(METADATA_NAME, dict(sorted(record.items())))
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap's Writer.finish is unannotated
        self._finished = True
        return WriteTotals(episodes, transitions, owned["content_sha256"], record)


# --------------------------------------------------------------------------- opening


@dataclass(frozen=True, slots=True)
class OpenDataset:
    """A dataset file that passed the checks of ``open_dataset``.

    Attributes:
        path: the file.
        stream: the open file (valid inside the ``open_dataset`` block).
        reader: an ``mcap`` seeking reader over ``stream``.
        metadata: the ``crowdlens.dataset`` record.
        schema_version: its ``schema_version``.
        channels: topic → channel id.
    """

    path: Path
    stream: IO[bytes]
    reader: Any
    metadata: Mapping[str, str]
    schema_version: int
    channels: Mapping[str, int]


@contextmanager
def open_dataset(path: str | os.PathLike[str]) -> Iterator[OpenDataset]:
    """Open a crowdlens dataset for reading, refusing anything a reader would misread.

    Raises:
        CrowdlensError: the file is missing, not MCAP, truncated (no end magic: an interrupted
            write or copy), not a crowdlens dataset, of a newer or foreign schema, or corrupt.
    """
    from mcap.reader import make_reader

    file = Path(path)
    if not file.exists():
        raise CrowdlensError(f"{file}: no such file")
    if file.is_dir():
        raise CrowdlensError(f"{file}: is a directory, not an MCAP file")
    if not file.is_file():  # a FIFO or device would block the first read forever
        raise CrowdlensError(f"{file}: not a regular file (a pipe or device?); give an MCAP file")
    size = file.stat().st_size
    with open(file, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise CrowdlensError(f"{file}: not an MCAP file (it does not start with the MCAP magic)")
        stream.seek(max(0, size - len(MCAP_MAGIC)))
        if size < 2 * len(MCAP_MAGIC) or stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise CrowdlensError(f"{file}: truncated MCAP file (no end magic); was the write interrupted?")
        _check_summary_crc(file, stream, size)
        stream.seek(0)
        try:
            reader = make_reader(stream)
            summary = reader.get_summary()
        except Exception as exc:  # McapError, or bare struct/index errors on a torn file
            raise CrowdlensError(f"{file}: corrupt MCAP file ({_reason(exc)})") from None
        if summary is None:
            raise CrowdlensError(f"{file}: MCAP file without a summary; not written by crowdlens")
        try:
            records = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
        except Exception as exc:
            raise CrowdlensError(f"{file}: corrupt MCAP metadata ({_reason(exc)})") from None
        if not records:
            raise CrowdlensError(f"{file}: not a crowdlens dataset (no '{METADATA_NAME}' metadata record)")
        metadata = dict(records[0].metadata)
        version_text = metadata.get("schema_version", "")
        if not version_text.isdigit():
            raise CrowdlensError(f"{file}: '{METADATA_NAME}' has no valid schema_version ({version_text!r})")
        version = int(version_text)
        if version > DATASET_SCHEMA_VERSION:
            raise CrowdlensError(
                f"{file}: dataset schema version {version} is newer than this crowdlens reads ({DATASET_SCHEMA_VERSION}); upgrade crowdlens"
            )
        if version < DATASET_SCHEMA_VERSION:
            raise CrowdlensError(
                f"{file}: dataset schema version {version} is obsolete (this crowdlens reads "
                f"{DATASET_SCHEMA_VERSION}); regenerate the dataset"
            )
        channels = {channel.topic: channel.id for channel in summary.channels.values()}
        expected = {TRANSITION_TOPIC: TRANSITION_SCHEMA, EPISODE_TOPIC: EPISODE_SCHEMA}
        for topic, schema_name in expected.items():
            if topic not in channels:
                raise CrowdlensError(f"{file}: no {topic} channel")
            channel = summary.channels[channels[topic]]
            schema = summary.schemas.get(channel.schema_id)
            if schema is None or schema.name != schema_name or schema.encoding != "protobuf":
                found = "none" if schema is None else f"{schema.encoding} {schema.name}"
                raise CrowdlensError(f"{file}: {topic} has schema {found}, expected protobuf {schema_name}")
        if metadata.get(METADATA_HASH_KEY) != metadata_digest(metadata):
            raise CrowdlensError(
                f"{file}: the '{METADATA_NAME}' record does not match its {METADATA_HASH_KEY} (edited, corrupt, or written by "
                "an older crowdlens); regenerate the dataset"
            )
        yield OpenDataset(path=file, stream=stream, reader=reader, metadata=metadata, schema_version=version, channels=channels)


_FOOTER = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_DATA_END = 1 + 8 + 4  # opcode, length, data_section_crc


def _read_footer(file: Path, stream: Any, size: int) -> tuple[int, int, int]:
    """The footer's position and its summary offset and summary CRC (0: none / not computed).

    Raises:
        CrowdlensError: a file too short for a footer, or a footer of another record type.
    """
    footer_at = size - len(MCAP_MAGIC) - _FOOTER
    if footer_at < len(MCAP_MAGIC):
        raise CrowdlensError(f"{file}: truncated MCAP file (no footer)")
    stream.seek(footer_at)
    footer = stream.read(_FOOTER)
    if footer[0] != 0x02:
        raise CrowdlensError(f"{file}: corrupt MCAP footer")
    summary_start, _summary_offsets, crc = struct.unpack_from("<QQI", footer, 9)
    return footer_at, summary_start, crc


def _check_summary_crc(file: Path, stream: Any, size: int) -> None:
    """Verify the footer's CRC of the summary section (chunk indexes, statistics, metadata index).

    A flipped byte there would otherwise send the reader to wrong offsets or make it skip
    chunks. A CRC of 0 means "not computed" (MCAP spec); crowdlens writers always compute it.

    Raises:
        CrowdlensError: a malformed footer or a summary that fails its CRC.
    """
    footer_at, summary_start, crc = _read_footer(file, stream, size)
    if summary_start == 0 or crc == 0:
        return
    if not len(MCAP_MAGIC) <= summary_start <= footer_at:
        raise CrowdlensError(f"{file}: corrupt MCAP footer (summary offset {summary_start} outside the file)")
    stream.seek(summary_start)
    body = stream.read(footer_at + _FOOTER - 4 - summary_start)
    if zlib.crc32(body) != crc:
        raise CrowdlensError(f"{file}: the MCAP summary fails its CRC check; the file is corrupt")


def check_data_crc(dataset: OpenDataset) -> None:
    """Verify the DataEnd record's CRC of the whole data section (every chunk and record, also
    those of topics a reader skips). A CRC of 0 means "not computed".

    Raises:
        CrowdlensError: the data section fails its CRC.
    """
    file, stream = dataset.path, dataset.stream
    footer_at, summary_start, _summary_crc = _read_footer(file, stream, file.stat().st_size)
    data_end_at = (summary_start or footer_at) - _DATA_END
    if data_end_at < len(MCAP_MAGIC):
        raise CrowdlensError(f"{file}: corrupt MCAP layout (no DataEnd record)")
    stream.seek(data_end_at)
    record = stream.read(_DATA_END)
    if record[0] != 0x0F:
        raise CrowdlensError(f"{file}: corrupt MCAP layout (no DataEnd record before the summary)")
    (crc,) = struct.unpack_from("<I", record, 9)
    if crc == 0:
        return
    stream.seek(0)
    running, left = 0, data_end_at
    while left:
        block = stream.read(min(left, 1 << 24))
        if not block:
            raise CrowdlensError(f"{file}: truncated MCAP data section")
        running = zlib.crc32(block, running)
        left -= len(block)
    if running != crc:
        raise CrowdlensError(f"{file}: the MCAP data section fails its CRC check; the file is corrupt")


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 120 else text[:117] + "..."


def metadata_json(metadata: Mapping[str, str], key: str) -> Any:
    """A JSON-valued metadata entry, decoded; a missing or malformed entry is a ``CrowdlensError``."""
    try:
        return json.loads(metadata[key])
    except (KeyError, json.JSONDecodeError):
        raise CrowdlensError(f"'{METADATA_NAME}' has no valid JSON under {key!r}") from None


MAX_CHUNK_BYTES = 1 << 30
"""Largest decompressed chunk a reader accepts (crowdlens writes chunks of a few MB)."""
_MESSAGE_OPCODE = 0x05
_MESSAGE_INDEX_OPCODE = 0x07
_RECORD_HEADER = 9  # opcode u8 + content length u64
_MESSAGE_HEADER = 22  # channel id u16, sequence u32, log time u64, publish time u64


@dataclass(frozen=True, slots=True)
class MessageBlock:
    """The messages of one topic: payload k is ``data[starts[k]:ends[k]]``, in file order.

    Attributes:
        data: the decompressed chunks that hold the topic, concatenated.
        starts, ends: (K,) int64 byte range of each payload.
    """

    data: bytes
    starts: NDArray[np.int64]
    ends: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def payloads(self) -> list[bytes]:
        data = self.data
        return [data[s:e] for s, e in zip(self.starts.tolist(), self.ends.tolist(), strict=True)]


def read_topic(dataset: OpenDataset, topic: str) -> MessageBlock:
    """All messages of ``topic``, read straight from the chunks.

    The mcap package's reader builds a Python object per record, which costs more than the
    protobuf decoding itself. Here the chunk index says which chunks hold the topic (others
    are not even read), the message index gives the byte offset of each of its messages in
    the decompressed chunk, and the payload ranges follow with numpy. Chunk CRCs are checked.
    A chunk without a message index is scanned record by record.

    Raises:
        CrowdlensError: a chunk or an index is corrupt.
    """
    summary = dataset.reader.get_summary()
    channel_id = dataset.channels[topic]
    pieces: list[bytes] = []
    starts: list[NDArray[np.int64]] = []
    ends: list[NDArray[np.int64]] = []
    base = 0
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if index.message_index_offsets and channel_id not in index.message_index_offsets:
            continue
        data = _chunk_bytes(dataset, index)
        if channel_id in index.message_index_offsets:
            offsets = np.sort(_message_index(dataset, index.message_index_offsets[channel_id], channel_id))
        else:
            offsets = _scan_offsets(dataset, data, channel_id)
        chunk = np.frombuffer(data, dtype=np.uint8)
        if len(offsets):
            if int(offsets.min()) < 0 or int(offsets.max()) + _RECORD_HEADER + _MESSAGE_HEADER > len(data):
                raise CrowdlensError(f"{dataset.path}: message index points outside its chunk")
            header = chunk[offsets[:, None] + np.arange(_RECORD_HEADER + 2)]  # opcode, length, channel id
            lengths = np.ascontiguousarray(header[:, 1:9]).view("<u8").ravel().astype(np.int64)
            channels = np.ascontiguousarray(header[:, 9:11]).view("<u2").ravel()
            if (header[:, 0] != _MESSAGE_OPCODE).any() or (channels != channel_id).any():
                raise CrowdlensError(f"{dataset.path}: message index does not match its chunk")
            if int((offsets + _RECORD_HEADER + lengths).max()) > len(data) or (lengths < _MESSAGE_HEADER).any():
                raise CrowdlensError(f"{dataset.path}: corrupt message record in chunk at byte {index.chunk_start_offset}")
            starts.append(base + offsets + _RECORD_HEADER + _MESSAGE_HEADER)
            ends.append(base + offsets + _RECORD_HEADER + lengths)
        pieces.append(data)
        base += len(data)
    if not summary.chunk_indexes:  # unchunked file: let the mcap package walk it
        payloads = [m.data for _, _, m in dataset.reader.iter_messages(topics=[topic], log_time_order=False)]
        lengths_list = [len(p) for p in payloads]
        stops = np.cumsum(np.asarray(lengths_list, dtype=np.int64))
        pieces, starts, ends = payloads, [stops - np.asarray(lengths_list, dtype=np.int64)], [stops]
    empty = np.zeros(0, dtype=np.int64)
    block = MessageBlock(
        data=b"".join(pieces),
        starts=np.concatenate(starts) if starts else empty,
        ends=np.concatenate(ends) if ends else empty,
    )
    # An index that skips a chunk (a flipped byte in a ChunkIndex) would silently drop messages:
    # the statistics record says how many there are.
    stats = summary.statistics
    expected = None if stats is None else stats.channel_message_counts.get(channel_id)
    if expected is None:
        raise CrowdlensError(f"{dataset.path}: no message count for {topic} in the summary; not written by crowdlens, or corrupt")
    if len(block) != expected:
        raise CrowdlensError(
            f"{dataset.path}: read {len(block)} of the {expected} {topic} messages its summary counts; the file's index is corrupt"
        )
    return block


def _message_index(dataset: OpenDataset, offset: int, channel_id: int) -> NDArray[np.int64]:
    """Offsets of one channel's messages in a decompressed chunk, from its MessageIndex record."""
    stream = dataset.stream
    if not 0 <= offset < dataset.path.stat().st_size:
        raise CrowdlensError(f"{dataset.path}: message index offset {offset} outside the file")
    stream.seek(offset)
    head = stream.read(_RECORD_HEADER + 6)
    if len(head) < _RECORD_HEADER + 6 or head[0] != _MESSAGE_INDEX_OPCODE:
        raise CrowdlensError(f"{dataset.path}: corrupt message index at byte {offset}")
    (index_channel, size) = struct.unpack_from("<HI", head, _RECORD_HEADER)
    body = stream.read(size)
    if index_channel != channel_id or len(body) != size or size % 16:
        raise CrowdlensError(f"{dataset.path}: corrupt message index at byte {offset}")
    return np.frombuffer(body, dtype=[("log_time", "<u8"), ("offset", "<u8")])["offset"].astype(np.int64)


def _scan_offsets(dataset: OpenDataset, data: bytes, channel_id: int) -> NDArray[np.int64]:
    """Offsets of one channel's message records, by walking the chunk's records."""
    offsets = []
    pos, end = 0, len(data)
    unpack = struct.unpack_from
    while pos + _RECORD_HEADER <= end:
        (length,) = unpack("<Q", data, pos + 1)
        if data[pos] == _MESSAGE_OPCODE and unpack("<H", data, pos + _RECORD_HEADER)[0] == channel_id:
            offsets.append(pos)
        pos += _RECORD_HEADER + length
    if pos != end:
        raise CrowdlensError(f"{dataset.path}: corrupt chunk records")
    return np.asarray(offsets, dtype=np.int64)


def _chunk_bytes(dataset: OpenDataset, index: Any) -> bytes:
    """The decompressed records of one chunk, CRC-checked."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    size = dataset.path.stat().st_size
    if not 0 <= index.chunk_start_offset < size or not 0 <= index.chunk_length <= size:
        raise CrowdlensError(f"{dataset.path}: chunk index points outside the file")
    try:
        dataset.stream.seek(index.chunk_start_offset + _RECORD_HEADER)
        chunk = Chunk.read(ReadDataStream(dataset.stream))
        if chunk.uncompressed_size > MAX_CHUNK_BYTES:
            raise CrowdlensError(
                f"{dataset.path}: chunk at byte {index.chunk_start_offset} claims {chunk.uncompressed_size} bytes (corrupt)"
            )
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise CrowdlensError(f"{dataset.path}: unsupported chunk compression {chunk.compression!r}")
    except CrowdlensError:
        raise
    except Exception as exc:
        raise CrowdlensError(f"{dataset.path}: corrupt chunk at byte {index.chunk_start_offset} ({_reason(exc)})") from None
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CrowdlensError(f"{dataset.path}: chunk at byte {index.chunk_start_offset} fails its CRC check")
    return data
