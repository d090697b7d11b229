"""``crowdlens data info`` / ``data validate``: what a dataset holds, and whether it is well formed."""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crowdlens.data.loader import DatasetInfo, StepColumns, decode_steps
from crowdlens.data.mcap_io import OpenDataset, check_data_crc, content_digest, open_dataset, read_topic
from crowdlens.data.schema import (
    ENDING_EVENTS,
    EPISODE_TOPIC,
    EVENT_NAMES,
    FINAL_ACTION,
    METADATA_NAME,
    OUTCOME_NAMES,
    OUTCOME_OF_EVENT,
    TRANSITION_TOPIC,
    message_classes,
)
from crowdlens.errors import CrowdlensError
from crowdlens.provenance import file_sha256
from crowdlens.sim.actions import HEADINGS, N_ACTIONS, N_SPEEDS, SPEED_FRACTIONS

TOP_ACTIONS = 5
REQUIRED_METADATA = (
    "schema_version",
    "episodes",
    "transitions",
    "content_sha256",
    "config",
    "config_hash",
    "crowdlens_version",
    "seed",
)
PROVENANCE_KEYS = (
    "crowdlens_version",
    "schema_version",
    "generator",
    "expert",
    "seed",
    "config_hash",
    "content_sha256",
    "python",
    "numpy",
)


def action_label(action: int) -> str:
    """``stop`` or ``<speed>·v_pref @ <heading>°`` (world frame) for an action index."""
    if action == 0:
        return "stop"
    speed, heading = SPEED_FRACTIONS[(action - 1) % N_SPEEDS], np.degrees(HEADINGS[(action - 1) // N_SPEEDS])
    return f"{speed:.2f}·v_pref @ {heading:.1f}°"


@dataclass(frozen=True, slots=True)
class EpisodeSummaries:
    """The decoded ``/crowdlens/episode`` messages of a file (E episodes), in file order."""

    episode: np.ndarray
    outcome: list[str]
    length: np.ndarray
    nav_time: np.ndarray
    min_separation: np.ndarray


def decode_episodes(dataset: OpenDataset) -> EpisodeSummaries:
    parse = message_classes().episode.FromString
    try:
        msgs = [parse(p) for p in read_topic(dataset, EPISODE_TOPIC).payloads()]
    except CrowdlensError:
        raise
    except Exception as exc:
        raise CrowdlensError(f"{dataset.path}: undecodable episode message ({exc})") from None
    return EpisodeSummaries(
        episode=np.asarray([m.episode_id for m in msgs], dtype=np.int64),
        outcome=[OUTCOME_NAMES.get(m.outcome, f"unknown({m.outcome})") for m in msgs],
        length=np.asarray([m.length for m in msgs], dtype=np.int64),
        nav_time=np.asarray([m.nav_time for m in msgs], dtype=np.float64),
        min_separation=np.asarray([m.min_separation for m in msgs], dtype=np.float64),
    )


def dataset_summary(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Counts, outcome rates, mean length, most frequent actions, config and provenance of a file.

    Returns:
        A JSON-ready dict (the keys of ``crowdlens data info --json``, datasets/README.md).
    """
    with open_dataset(path) as dataset:
        steps = decode_steps(dataset)
        episodes = decode_episodes(dataset)
        summary = dataset.reader.get_summary()
        info = DatasetInfo(path=dataset.path, file_sha256=file_sha256(dataset.path), metadata=dict(dataset.metadata))
    stats = summary.statistics
    topics = {
        channel.topic: int(stats.channel_message_counts.get(cid, 0)) if stats else None for cid, channel in sorted(summary.channels.items())
    }
    actions = steps.action[steps.action != FINAL_ACTION]
    counts = np.bincount(actions, minlength=N_ACTIONS) if actions.size else np.zeros(N_ACTIONS, dtype=np.int64)
    top = np.argsort(-counts, kind="stable")[:TOP_ACTIONS]
    n_episodes = len(episodes.outcome)
    outcome_counts = Counter(episodes.outcome)
    config = info.config
    return {
        "path": str(info.path),
        "size_bytes": info.path.stat().st_size,
        "file_sha256": info.file_sha256,
        "episodes": n_episodes,
        "transitions": int(actions.size),
        "outcome_rates": {name: outcome_counts.get(name, 0) / max(1, n_episodes) for name in OUTCOME_NAMES.values()},
        "mean_length": float(episodes.length.mean()) if n_episodes else 0.0,
        "top_actions": [
            {"action": int(a), "label": action_label(int(a)), "fraction": float(counts[a] / max(1, actions.size))} for a in top if counts[a]
        ],
        "config": config,
        "provenance": {key: info.metadata.get(key) for key in PROVENANCE_KEYS},
        "topics": topics,
    }


def format_dataset_info(info: dict[str, Any]) -> str:
    """The text of ``crowdlens data info`` for a ``dataset_summary``."""
    sim, cfg, prov = info["config"]["sim"], info["config"], info["provenance"]
    rates = "  ".join(f"{k} {v:.3f}" for k, v in info["outcome_rates"].items())
    actions = ", ".join(f"{a['action']} ({a['label']}) {a['fraction']:.1%}" for a in info["top_actions"])
    visible = "visible" if sim["robot_visible"] else "invisible"
    humans = "quantized" if sim["human_action_quantization"] else "continuous"
    lines = [
        f"{info['path']}  {info['size_bytes'] / 2**20:.1f} MiB  sha256 {info['file_sha256'][:16]}",
        f"  episodes     {info['episodes']}   transitions {info['transitions']}   mean length {info['mean_length']:.1f} steps",
        f"  outcomes     {rates}",
        f"  top actions  {actions}",
        f"  scenario     {sim['scenario']}, {sim['n_humans']} humans, robot {visible}, human actions {humans}, "
        f"expert {cfg['expert']}, dt {sim['dt']} s, time limit {sim['time_limit']} s, seed {cfg['seed']}",
        f"  provenance   crowdlens {prov['crowdlens_version']}, schema v{prov['schema_version']}, "
        f"config {prov['config_hash']}, content {str(prov['content_sha256'])[:16]}, "
        f"python {prov['python']}, numpy {prov['numpy']}",
        "  topics       " + ", ".join(f"{t} {n}" for t, n in info["topics"].items()),
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- validation


@dataclass(frozen=True, slots=True)
class ValidationReport:
    """A file that passed ``validate_dataset``: what was checked."""

    path: str
    episodes: int
    transitions: int
    content_sha256: str


def validate_dataset(path: str | os.PathLike[str]) -> ValidationReport:
    """Check a dataset end to end; the first problem found is raised as a one-line ``CrowdlensError``.

    Checks, in order: the file opens as a crowdlens dataset of this schema version (its summary
    CRC and metadata hash hold); the data section's CRC holds (every chunk, also the viewer
    topics'); every
    message decodes; the metadata has its required keys and a generation config; within
    each episode the steps run 0, 1, … with no gap or repeat, every step but the last
    carries an action in [0, 81), the last is a final observation
    (action −1) with exactly one of terminated / truncated and an ending event, and only the
    step before it is flagged; every episode has one summary that matches it; the metadata
    counts and the content hash match the messages.
    """
    with open_dataset(path) as dataset:
        check_data_crc(dataset)
        steps = decode_steps(dataset)
        episodes = decode_episodes(dataset)
        digest = _content_hash(dataset)
        metadata = dict(dataset.metadata)
        name = str(dataset.path)
    absent = [key for key in REQUIRED_METADATA if key not in metadata]
    if absent:
        raise CrowdlensError(f"{name}: '{METADATA_NAME}' metadata lacks {absent[0]!r}")
    _ = DatasetInfo(path=Path(name), file_sha256="", metadata=metadata).config  # raises if malformed
    problem = _first_episode_problem(steps)
    if problem:
        raise CrowdlensError(f"{name}: {problem}")
    ids = np.unique(steps.episode)
    summaries = Counter(episodes.episode.tolist())
    for episode_id, count in summaries.items():
        if count > 1:
            raise CrowdlensError(f"{name}: episode {episode_id} has {count} summaries")
    missing = [int(e) for e in ids if int(e) not in summaries]
    if missing:
        raise CrowdlensError(f"{name}: episode {missing[0]} has no summary on {EPISODE_TOPIC}")
    extra = sorted(set(summaries) - set(ids.tolist()))
    if extra:
        raise CrowdlensError(f"{name}: summary of episode {extra[0]} has no messages on {TRANSITION_TOPIC}")
    final = steps.action == FINAL_ACTION
    final_event = dict(zip(steps.episode[final].tolist(), steps.event[final].tolist(), strict=True))
    final_step = dict(zip(steps.episode[final].tolist(), steps.step[final].tolist(), strict=True))
    for episode_id, outcome, length in zip(episodes.episode.tolist(), episodes.outcome, episodes.length.tolist(), strict=True):
        if final_step[episode_id] != length:
            raise CrowdlensError(f"{name}: episode {episode_id}: summary length {length}, messages {final_step[episode_id]}")
        expected = OUTCOME_OF_EVENT[final_event[episode_id]]
        if outcome != expected:
            raise CrowdlensError(f"{name}: episode {episode_id}: summary outcome {outcome}, final event {expected}")
    n_transitions = int(np.count_nonzero(~final))
    for key, actual in (("episodes", len(ids)), ("transitions", n_transitions)):
        if metadata.get(key) != str(actual):
            raise CrowdlensError(f"{name}: metadata says {key}={metadata.get(key)}, the file holds {actual}")
    if metadata.get("content_sha256") != digest:
        raise CrowdlensError(f"{name}: content hash mismatch (metadata {metadata.get('content_sha256')}, messages {digest})")
    return ValidationReport(path=name, episodes=len(ids), transitions=n_transitions, content_sha256=digest)


def _content_hash(dataset: OpenDataset) -> str:
    blocks = [read_topic(dataset, topic) for topic in (TRANSITION_TOPIC, EPISODE_TOPIC)]
    digests = []
    for block in blocks:
        digest = hashlib.sha256()
        for payload in block.payloads():
            digest.update(len(payload).to_bytes(4, "little"))
            digest.update(payload)
        digests.append(digest)
    return content_digest(*digests)


def _first_episode_problem(steps: StepColumns) -> str | None:
    """The first malformed episode (in file order of first appearance), described in one phrase."""
    if len(steps.episode) == 0:
        return "no transition messages"
    order = np.lexsort((steps.step, steps.episode))
    episode, step, action = steps.episode[order], steps.step[order], steps.action[order]
    terminated, truncated, event = steps.terminated[order], steps.truncated[order], steps.event[order]
    n_humans = steps.n_humans[order]
    bounds = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1], True])
    _, first_seen = np.unique(steps.episode, return_index=True)
    by_appearance = np.argsort(first_seen, kind="stable")  # report in the order episodes appear in the file
    for k in by_appearance.tolist():
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        eid = int(episode[lo])
        s = step[lo:hi]
        expected = np.arange(hi - lo)
        if (s != expected).any():
            i = int(np.flatnonzero(s != expected)[0])
            if i == 0:
                return f"episode {eid}: starts at step {int(s[0])}, not 0"
            what = "repeated" if s[i] == s[i - 1] else f"follows step {int(s[i - 1])} (gap)"
            return f"episode {eid}: step {int(s[i])} {what}"
        a = action[lo:hi]
        if a[-1] != FINAL_ACTION:
            return f"episode {eid}: not closed (step {int(s[-1])} has action {int(a[-1])}, no final observation)"
        inner = a[:-1]
        if ((inner < 0) | (inner >= N_ACTIONS)).any():
            i = int(np.flatnonzero((inner < 0) | (inner >= N_ACTIONS))[0])
            return f"episode {eid}: step {i} has action {int(inner[i])}, outside [0, {N_ACTIONS})"
        if hi - lo < 2:
            return f"episode {eid}: no transitions before its final observation"
        term, trunc = terminated[lo:hi], truncated[lo:hi]
        if term[-1] == trunc[-1]:
            return f"episode {eid}: final observation must set exactly one of terminated / truncated"
        last_event = int(event[hi - 1])
        if last_event not in ENDING_EVENTS:
            return f"episode {eid}: final observation has event {EVENT_NAMES.get(last_event, last_event)}, not an outcome"
        if (OUTCOME_OF_EVENT[last_event] == "timeout") != bool(trunc[-1]):
            return f"episode {eid}: final event {EVENT_NAMES[last_event]} disagrees with its truncated flag"
        if term[-2] != term[-1] or trunc[-2] != trunc[-1] or term[:-2].any() or trunc[:-2].any():
            return f"episode {eid}: terminated / truncated set on a step other than the last"
        if (n_humans[lo:hi] != n_humans[lo]).any():
            return f"episode {eid}: the number of humans changes"
    return None
