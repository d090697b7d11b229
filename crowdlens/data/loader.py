"""Load crowdlens MCAP datasets into ``TransitionArrays`` for training, with their provenance.

Only ``/crowdlens/transition`` is read. Each message is one state; a transition pairs a
message that carries an action with the next message of the same episode (the final
observation closes every episode). Files with different human counts are padded to the
largest count and masked.

Episode ids: in a single file the loaded ``episode`` is the episode seed. When several files
are loaded together, file i's ids are offset by ``i · EPISODE_FILE_STRIDE`` (2⁴⁰), so ids stay
unique even if two files share seeds; ``episode % EPISODE_FILE_STRIDE`` is the seed and
``episode // EPISODE_FILE_STRIDE`` the file's position in the load.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import GenerateConfig, from_dict
from crowdlens.data.mcap_io import OpenDataset, metadata_json, open_dataset, read_topic
from crowdlens.data.schema import FINAL_ACTION, HUMAN_DIM, ROBOT_DIM, TRANSITION_TOPIC, message_classes
from crowdlens.data.transitions import TransitionArrays
from crowdlens.data.wire import Kind, Packed, WireError, decode_flat
from crowdlens.errors import CrowdlensError
from crowdlens.provenance import file_sha256

EPISODE_FILE_STRIDE = 1 << 40
"""Offset between the episode ids of consecutive files in one load; file episode ids must be below it."""

PathsLike = str | os.PathLike[str] | Iterable[str | os.PathLike[str]]


@dataclass(frozen=True, slots=True)
class DatasetInfo:
    """One dataset file's provenance: its ``crowdlens.dataset`` metadata and its sha256.

    Attributes:
        path: the file.
        file_sha256: hex sha256 of the file's bytes (what trainers record as an input).
        metadata: the raw ``crowdlens.dataset`` record (str → str, see datasets/README.md).
    """

    path: Path
    file_sha256: str
    metadata: Mapping[str, str]

    @property
    def schema_version(self) -> int:
        return int(self.metadata["schema_version"])

    @property
    def episodes(self) -> int:
        return int(self.metadata["episodes"])

    @property
    def transitions(self) -> int:
        return int(self.metadata["transitions"])

    @property
    def content_sha256(self) -> str:
        return self.metadata["content_sha256"]

    @property
    def config(self) -> dict[str, Any]:
        """The generation config (``GenerateConfig`` as a dict, the simulator under ``sim``)."""
        value = metadata_json(self.metadata, "config")
        if not isinstance(value, dict) or not isinstance(value.get("sim"), dict):
            raise CrowdlensError(f"{self.path}: the metadata config is not a generation config")
        return value

    @property
    def dt(self) -> float:
        """Simulation step (s)."""
        return float(self.config["sim"]["dt"])

    def generate_config(self) -> GenerateConfig:
        """The config rebuilt as a ``GenerateConfig`` (strict: fails on files of another version)."""
        try:
            return from_dict(GenerateConfig, self.config)
        except (TypeError, ValueError) as exc:
            raise CrowdlensError(f"{self.path}: config does not match this crowdlens ({exc})") from None


@dataclass(frozen=True, slots=True)
class LoadedDataset:
    """Transitions of one or more files plus each file's provenance.

    Attributes:
        transitions: all transitions, file by file, episodes sorted by id, steps in order.
        files: one ``DatasetInfo`` per file, in load order.
    """

    transitions: TransitionArrays
    files: tuple[DatasetInfo, ...]

    @property
    def inputs(self) -> dict[str, str]:
        """file name → sha256, for ``crowdlens.provenance.build_manifest(inputs=...)``."""
        return dataset_inputs(self.files)

    @property
    def environments(self) -> dict[str, dict[str, Any]]:
        """file name → the simulator config (``SimConfig`` as a dict) its episodes were generated in,
        under the names of :attr:`inputs`: what checkpoints record as their training environments."""
        return dataset_environments(self.files)


def _input_names(files: Sequence[DatasetInfo]) -> list[str]:
    """Each file's name as an input (the full path when two files share a name)."""
    names = [f.path.name for f in files]
    return [f.path.name if names.count(f.path.name) == 1 else str(f.path) for f in files]


def dataset_inputs(files: Sequence[DatasetInfo]) -> dict[str, str]:
    """file name → sha256 of each file (the full path when two files share a name)."""
    return {name: f.file_sha256 for name, f in zip(_input_names(files), files, strict=True)}


def dataset_environments(files: Sequence[DatasetInfo]) -> dict[str, dict[str, Any]]:
    """file name → the simulator config of each file (named as by :func:`dataset_inputs`)."""
    return {name: dict(f.config["sim"]) for name, f in zip(_input_names(files), files, strict=True)}


def expand_paths(paths: PathsLike) -> list[Path]:
    """Files to load: each path as given, a directory standing for its ``*.mcap`` files (sorted)."""
    items = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    files: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            shards = sorted(path.glob("*.mcap"))
            if not shards:
                raise CrowdlensError(f"{path}: no .mcap files in this directory")
            files.extend(shards)
        else:
            files.append(path)
    if not files:
        raise CrowdlensError("no dataset files given")
    return files


def _info(dataset: OpenDataset) -> DatasetInfo:
    return DatasetInfo(path=dataset.path, file_sha256=file_sha256(dataset.path), metadata=dict(dataset.metadata))


def read_info(path: str | os.PathLike[str]) -> DatasetInfo:
    """A file's provenance; raises ``CrowdlensError`` if it is not a readable crowdlens dataset."""
    with open_dataset(path) as dataset:
        info = _info(dataset)
    _ = info.config  # fail early on a malformed config
    return info


@dataclass(frozen=True, slots=True)
class StepColumns:
    """Every message of ``/crowdlens/transition`` of one file, decoded, in file order (K messages).

    Attributes:
        episode: (K,) int64 episode id.
        step: (K,) int64.
        robot: (K, 9) float32 robot state.
        humans: (K, N, 5) float32, padded to the file's largest human count.
        n_humans: (K,) int64.
        action: (K,) int64, −1 on final observations.
        reward: (K,) float64.
        terminated, truncated: (K,) bool.
        event: (K,) int64 event code.
    """

    episode: NDArray[np.int64]
    step: NDArray[np.int64]
    robot: NDArray[np.float32]
    humans: NDArray[np.float32]
    n_humans: NDArray[np.int64]
    action: NDArray[np.int64]
    reward: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    event: NDArray[np.int64]


TRANSITION_FIELDS: dict[int, Kind] = {
    1: "uint",
    2: "uint",
    4: "packed_float",
    5: "packed_float",
    6: "uint",
    7: "sint",
    9: "double",
    10: "bool",
    11: "bool",
    12: "uint",
}
"""The ``crowdlens.v1.Transition`` fields the loader needs, by field number (schema.py)."""


def decode_steps(dataset: OpenDataset) -> StepColumns:
    """Decode the transition topic of an open dataset into columns.

    Uses the vectorized decoder of ``crowdlens.data.wire`` (52k messages in ~0.12 s) and the
    protobuf runtime when a file uses an encoding that decoder leaves to it.
    """
    block = read_topic(dataset, TRANSITION_TOPIC)
    try:
        fields = decode_flat(block.data, block.starts, block.ends, TRANSITION_FIELDS)
    except WireError as exc:
        raise CrowdlensError(f"{dataset.path}: undecodable transition message ({exc})") from None
    if fields is None:
        return _decode_steps_runtime(dataset.path, block.payloads())
    robot, humans = fields[4], fields[5]
    assert isinstance(robot, Packed) and isinstance(humans, Packed)
    return _columns(
        dataset.path,
        episode=fields[1],
        step=fields[2],
        robot=robot.values,
        robot_counts=robot.counts,
        humans=humans.values,
        human_counts=humans.counts,
        n_humans=fields[6],
        action=fields[7],
        reward=fields[9],
        terminated=fields[10],
        truncated=fields[11],
        event=fields[12],
    )


def _decode_steps_runtime(path: Path, payloads: list[bytes]) -> StepColumns:
    """The same columns through the protobuf runtime, one message at a time (~8 µs each, 3.5× slower)."""
    parse = message_classes().transition.FromString
    episode, step, n_humans, action, event, reward, terminated, truncated = ([] for _ in range(8))
    robot: list[float] = []
    humans: list[float] = []
    robot_counts, human_counts = [], []
    try:
        for payload in payloads:
            msg = parse(payload)
            episode.append(msg.episode_id)
            step.append(msg.step)
            robot.extend(msg.robot)
            robot_counts.append(len(msg.robot))
            humans.extend(msg.humans)
            human_counts.append(len(msg.humans))
            n_humans.append(msg.n_humans)
            action.append(msg.action)
            reward.append(msg.reward)
            terminated.append(msg.terminated)
            truncated.append(msg.truncated)
            event.append(msg.event)
    except Exception as exc:  # google.protobuf.message.DecodeError and friends
        raise CrowdlensError(f"{path}: undecodable transition message ({exc})") from None
    return _columns(
        path,
        episode=episode,
        step=step,
        robot=robot,
        robot_counts=robot_counts,
        humans=humans,
        human_counts=human_counts,
        n_humans=n_humans,
        action=action,
        reward=reward,
        terminated=terminated,
        truncated=truncated,
        event=event,
    )


def _columns(path: Path, **raw: Any) -> StepColumns:
    """Check the decoded fields' shapes and pad the humans to the file's largest count."""
    counts = np.asarray(raw["n_humans"], dtype=np.int64)
    count = len(counts)
    if (np.asarray(raw["robot_counts"]) != ROBOT_DIM).any():
        raise CrowdlensError(f"{path}: a transition message has a robot state without {ROBOT_DIM} values")
    if (np.asarray(raw["human_counts"], dtype=np.int64) != counts * HUMAN_DIM).any():
        raise CrowdlensError(f"{path}: a transition message's humans do not match its n_humans")
    flat = np.asarray(raw["humans"], dtype=np.float32)
    width = int(counts.max()) if count else 0
    if (counts == width).all():
        padded = flat.reshape(count, width, HUMAN_DIM)
    else:  # mixed human counts within one file: scatter each row into the padded block
        padded = np.zeros((count, width, HUMAN_DIM), dtype=np.float32)
        rows = np.repeat(np.arange(count), counts)
        slots = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        padded[rows, slots] = flat.reshape(-1, HUMAN_DIM)
    return StepColumns(
        episode=np.asarray(raw["episode"], dtype=np.int64),
        step=np.asarray(raw["step"], dtype=np.int64),
        robot=np.asarray(raw["robot"], dtype=np.float32).reshape(count, ROBOT_DIM),
        humans=padded,
        n_humans=counts,
        action=np.asarray(raw["action"], dtype=np.int64),
        reward=np.asarray(raw["reward"], dtype=np.float64),
        terminated=np.asarray(raw["terminated"], dtype=bool),
        truncated=np.asarray(raw["truncated"], dtype=bool),
        event=np.asarray(raw["event"], dtype=np.int64),
    )


def _pad(humans: NDArray[np.float32], width: int) -> NDArray[np.float32]:
    if humans.shape[1] == width:
        return humans
    out = np.zeros((humans.shape[0], width, HUMAN_DIM), dtype=np.float32)
    out[:, : humans.shape[1]] = humans
    return out


def _mask(n_humans: NDArray[np.int64], width: int) -> NDArray[np.bool_]:
    return np.arange(width)[None, :] < n_humans[:, None]


def _file_transitions(path: Path, cols: StepColumns, episode_offset: int) -> dict[str, NDArray[Any]]:
    """Pair each acting message with the next one, checking that episodes are contiguous and closed."""
    if cols.episode.size and int(cols.episode.max()) >= EPISODE_FILE_STRIDE:
        raise CrowdlensError(f"{path}: episode ids must be below 2^40 to be loaded")
    order = np.lexsort((cols.step, cols.episode))  # by episode, then step; stable
    episode, step, action = cols.episode[order], cols.step[order], cols.action[order]
    acting = np.flatnonzero(action != FINAL_ACTION)
    nxt = acting + 1
    broken = nxt >= len(order)
    broken[~broken] = (episode[nxt[~broken]] != episode[acting[~broken]]) | (step[nxt[~broken]] != step[acting[~broken]] + 1)
    if broken.any():
        k = acting[np.flatnonzero(broken)[0]]
        raise CrowdlensError(
            f"{path}: episode {episode[k]} step {step[k]} is not followed by step {step[k] + 1} "
            "(a gap or a missing final observation); run 'crowdlens data validate'"
        )
    firsts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]]) if len(order) else np.zeros(0, dtype=np.int64)
    if (step[firsts] != 0).any():
        k = firsts[np.flatnonzero(step[firsts] != 0)[0]]
        raise CrowdlensError(f"{path}: episode {episode[k]} starts at step {step[k]}, not 0")
    src, dst = order[acting], order[nxt]
    return {
        "robot": cols.robot[src],
        "humans": cols.humans[src],
        "n_humans": cols.n_humans[src],
        "action": cols.action[src],
        "reward": cols.reward[src].astype(np.float32),
        "next_robot": cols.robot[dst],
        "next_humans": cols.humans[dst],
        "next_n_humans": cols.n_humans[dst],
        "terminal": cols.terminated[src],
        "timeout": cols.truncated[src],
        "episode": cols.episode[src] + episode_offset,
        "step": cols.step[src],
    }


def load_dataset(paths: PathsLike) -> LoadedDataset:
    """Load one or more dataset files (or directories of them) into one ``TransitionArrays``.

    Args:
        paths: a file, a directory (its ``*.mcap`` files, sorted), or a sequence of those.

    Returns:
        The transitions (files in the given order; within a file by episode id, then step)
        and each file's provenance.

    Raises:
        CrowdlensError: a file is unreadable, of a foreign or newer schema, malformed, given
            twice (the same bytes under one or two names), or the files disagree on dt.
    """
    files = expand_paths(paths)
    infos: list[DatasetInfo] = []
    parts: list[dict[str, NDArray[Any]]] = []
    for index, path in enumerate(files):
        with open_dataset(path) as dataset:
            info = _info(dataset)
            cols = decode_steps(dataset)
        # The same file twice (a directory and one of its files, or a copy) would weigh its
        # transitions double in every batch without a word.
        twin = next((earlier for earlier in infos if earlier.file_sha256 == info.file_sha256), None)
        if twin is not None:
            same = "is given twice" if twin.path.resolve() == path.resolve() else f"holds the same bytes as {twin.path}"
            raise CrowdlensError(f"{path} {same}; pass each dataset once")
        if infos and info.dt != infos[0].dt:
            raise CrowdlensError(f"{path}: dt {info.dt} s differs from {infos[0].path}'s {infos[0].dt} s")
        infos.append(info)
        parts.append(_file_transitions(path, cols, index * EPISODE_FILE_STRIDE))
    width = max(max(p["humans"].shape[1], p["next_humans"].shape[1]) for p in parts)

    def cat(key: str) -> NDArray[Any]:
        return parts[0][key] if len(parts) == 1 else np.concatenate([p[key] for p in parts])

    humans = np.concatenate([_pad(p["humans"], width) for p in parts]) if len(parts) > 1 else _pad(parts[0]["humans"], width)
    next_humans = np.concatenate([_pad(p["next_humans"], width) for p in parts]) if len(parts) > 1 else _pad(parts[0]["next_humans"], width)
    transitions = TransitionArrays(
        robot=cat("robot"),
        humans=humans,
        human_mask=_mask(cat("n_humans"), width),
        action=cat("action"),
        reward=cat("reward"),
        next_robot=cat("next_robot"),
        next_humans=next_humans,
        next_human_mask=_mask(cat("next_n_humans"), width),
        terminal=cat("terminal"),
        timeout=cat("timeout"),
        episode=cat("episode"),
        step=cat("step"),
        dt=infos[0].dt,
    )
    return LoadedDataset(transitions=transitions, files=tuple(infos))


def load_transitions(paths: PathsLike) -> TransitionArrays:
    """``load_dataset(paths).transitions``: the training arrays of one or more dataset files."""
    return load_dataset(paths).transitions
