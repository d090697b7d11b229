"""Metric tables of an evaluation run: episodes and steps as Polars frames with declared schemas.

``episodes.parquet`` holds one row per episode (:data:`EPISODES_SCHEMA`), ``steps.parquet`` one
row per decision (:data:`STEPS_SCHEMA`) and ``summary.parquet`` one row per evaluated
configuration (:data:`SUMMARY_SCHEMA`): the paper's Table I metrics SR, TR, CR, RT and CT
(§V-B) plus the fallback share, the mean minimum separation and the discomfort frequency.
Units are in the column names: ``_s`` seconds, ``_m`` metres, ``_ms`` milliseconds, ``_nats``
for the LDM's G and δ. Every row of the episodes and steps tables carries the keys of its run
(method, encoder, scenario, humans and the detector's k, δ and novelty threshold), so no
question needs a join; method and scenario are Enums, like outcome.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from crowdlens.config import SCENARIOS
from crowdlens.errors import CrowdlensError
from crowdlens.eval.intervals import bootstrap_mean_interval, wilson_interval
from crowdlens.eval.methods import METHODS
from crowdlens.eval.records import Controller, EvalEpisode
from crowdlens.provenance import write_parquet_bytes
from crowdlens.sim.dynamics import Event
from crowdlens.sim.rollout import OUTCOMES

METRICS_SCHEMA_VERSION = "2"
"""Version of the episodes / steps / summary table schemas; bump on any column change."""
SCHEMA_VERSION_KEY = "crowdlens.schema_version"
MANIFEST_KEY = "crowdlens.manifest"
"""Parquet key-value metadata keys: the schema version and the run manifest (JSON)."""

OUTCOME = pl.Enum(list(OUTCOMES))
METHOD = pl.Enum(list(METHODS))
SCENARIO = pl.Enum(list(SCENARIOS))
# Enum categories in code order, so a Controller / Event code indexes its category.
CONTROLLER = pl.Enum([c.name.lower() for c in sorted(Controller)])  # policy, fallback
EVENT = pl.Enum([e.name.lower() for e in sorted(Event)])  # none, discomfort, collision, goal, timeout


def _schema(columns: Mapping[str, pl.DataType | type[pl.DataType]]) -> pl.Schema:
    """``pl.Schema(columns)``; the typed parameter lets mypy check a literal mixing dtype classes and instances."""
    return pl.Schema(columns)


RUN_KEYS_SCHEMA = _schema(
    {
        "run_id": pl.String,
        "method": METHOD,
        "encoder": pl.String,  # null for rule-based methods
        "scenario": SCENARIO,
        "humans": pl.Int16,
        "k": pl.Float32,  # δ = m + kσ; null unless the method has an LDM
        "delta_nats": pl.Float32,  # δ itself, nats; null unless the method has an LDM
        "novelty_threshold": pl.Float32,  # null unless ESM-NE
    }
)
"""The columns that identify a run, first on every row of the episodes and steps tables."""

EPISODES_SCHEMA = _schema(
    {
        **RUN_KEYS_SCHEMA,
        "episode_seed": pl.Int64,
        "outcome": OUTCOME,
        "nav_time_s": pl.Float32,  # until the episode ended (whatever the outcome)
        "path_length_m": pl.Float32,  # travelled by the robot
        "min_separation_m": pl.Float32,  # closest robot–human surface distance
        "discomfort_steps": pl.Int32,  # steps with 0 ≤ d_min < 0.2 m
        "fallback_steps": pl.Int32,  # decisions taken by the social-force fallback
        "switches": pl.Int32,  # controller changes
        "decision_ms_mean": pl.Float32,  # per single-state decision (batch 1)
        "decision_ms_p95": pl.Float32,  # 95th percentile over the episode's timed decisions
        "steps": pl.Int32,
        "recording": pl.String,  # .rrd path relative to the run directory, or null
        "recording_id": pl.String,
    }
)
"""Schema of ``episodes.parquet``: one row per episode."""

STEPS_SCHEMA = _schema(
    {
        **RUN_KEYS_SCHEMA,
        "episode_seed": pl.Int64,
        "step": pl.Int32,
        "time_s": pl.Float32,  # step · dt: when the decision is taken
        "ldm_value_nats": pl.Float32,  # G(h_t, π(s_t)); null without LDM
        "novelty": pl.Float32,  # ensemble std of Q; null without ensemble
        "controller": CONTROLLER,
        "action": pl.Int16,  # executed action index, −1 for a continuous command
        "policy_action": pl.Int16,  # the learned policy's proposal (its argmax), −1 for rule-based methods
        "admissible_actions": pl.Int16,  # actions the LDM filter admitted (G < δ); null without filter
        "filter_override": pl.Boolean,  # the filter executed another action than the argmax; null without filter
        "switch": pl.Boolean,  # controller differs from the previous step's (False at step 0)
        "event": EVENT,
        "d_min_m": pl.Float32,  # closest robot–human surface distance during the step
    }
)
"""Schema of ``steps.parquet``: one row per decision of every episode."""

TRAJECTORIES_SCHEMA = _schema(
    {
        "episode_seed": pl.Int64,
        "step": pl.Int32,  # state k = 0…T
        "agent": pl.Int16,  # 0 = the robot, then the humans
        "x_m": pl.Float32,  # world frame
        "y_m": pl.Float32,
        "radius_m": pl.Float32,
        "fallback": pl.Boolean,  # the fallback chose the decision taken in state k (the last state repeats the last)
    }
)
"""Schema of ``trajectories.parquet`` (``--latents``): every agent's position at every state of the recorded episodes."""

GROUP_KEYS: tuple[str, ...] = tuple(RUN_KEYS_SCHEMA)
"""What identifies one evaluated configuration in a summary."""

SUMMARY_SCHEMA = _schema(
    {
        **RUN_KEYS_SCHEMA,
        "episodes": pl.Int64,
        "success_rate": pl.Float64,  # SR
        "success_rate_lo": pl.Float64,  # Wilson 95 % interval of SR
        "success_rate_hi": pl.Float64,
        "timeout_rate": pl.Float64,  # TR
        "timeout_rate_lo": pl.Float64,
        "timeout_rate_hi": pl.Float64,
        "collision_rate": pl.Float64,  # CR
        "collision_rate_lo": pl.Float64,
        "collision_rate_hi": pl.Float64,
        "nav_time_s": pl.Float64,  # RT: mean over successful episodes; null without success
        "nav_time_s_lo": pl.Float64,  # bootstrap 95 % interval of RT (null without success)
        "nav_time_s_hi": pl.Float64,
        "decision_ms": pl.Float64,  # CT, ms: mean of the episodes' mean decision time
        "decision_ms_p95": pl.Float64,  # ms: mean of the episodes' 95th percentiles
        "fallback_share": pl.Float64,  # share of all decisions taken by the fallback
        "switches": pl.Float64,  # mean controller switches per episode
        "min_separation_m": pl.Float64,  # mean of the episodes' minimum separation
        "discomfort_freq": pl.Float64,  # share of all steps in discomfort (0 ≤ d_min < 0.2 m)
    }
)
"""Schema of ``summary.parquet``: one row per evaluated configuration (:data:`GROUP_KEYS`).

The ``*_lo`` / ``*_hi`` columns bound 95 % confidence intervals: Wilson score intervals for
SR, TR and CR, and a seeded percentile bootstrap of the mean for RT (``crowdlens.eval.intervals``).

CT is the mean over episodes of each episode's mean decision latency (every episode times the
same number of decisions, so this equals the mean over all timed decisions). The pooled 95th
percentile would need every raw latency; ``decision_ms_p95`` is instead the mean of the
per-episode 95th percentiles, the tail latency of a typical episode, which a single slow
outlier episode moves by only 1/episodes.
"""


def episode_recording_id(run_id: str, scenario: str, method: str, episode_seed: int) -> str:
    """The deterministic Rerun recording id of an episode: ``{run_id}-{scenario}-{method}-s{seed}``."""
    return f"{run_id}-{scenario}-{method}-s{episode_seed}"


def _latency_stats(decision_ms: NDArray[np.float64]) -> tuple[float | None, float | None]:
    """Mean and 95th percentile (linear interpolation) of an episode's latencies (ms)."""
    if decision_ms.size == 0:
        return None, None
    return float(decision_ms.mean()), float(np.percentile(decision_ms, 95))


def _null_nan(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


@dataclass(frozen=True, kw_only=True, slots=True)
class RunKeys:
    """What identifies an evaluation run: the values of :data:`RUN_KEYS_SCHEMA` on each of its rows.

    Attributes:
        run_id: the run directory name, e.g. ``eval-<config_hash>-s<seed>``.
        method: the method's name (``crowdlens.eval.methods.METHODS``).
        encoder: the policy's encoder (``sarl``, ``gcn``), None for rule-based methods.
        scenario: scenario name.
        humans: configured number of humans.
        k: the LDM threshold factor of δ = m + kσ, None without LDM.
        delta_nats: δ itself (nats), None without LDM.
        novelty_threshold: the ESM-NE novelty threshold, None when unused.
    """

    run_id: str
    method: str
    encoder: str | None
    scenario: str
    humans: int
    k: float | None = None
    delta_nats: float | None = None
    novelty_threshold: float | None = None

    def row(self) -> dict[str, Any]:
        """The key columns as one row (NaN thresholds become null)."""
        return {
            "run_id": self.run_id,
            "method": self.method,
            "encoder": self.encoder,
            "scenario": self.scenario,
            "humans": self.humans,
            "k": _null_nan(self.k),
            "delta_nats": _null_nan(self.delta_nats),
            "novelty_threshold": _null_nan(self.novelty_threshold),
        }


def episodes_frame(
    episodes: Sequence[EvalEpisode],
    keys: RunKeys,
    *,
    recording_paths: Sequence[str | None] | None = None,
) -> pl.DataFrame:
    """One row per episode with :data:`EPISODES_SCHEMA`, sorted by episode_seed.

    Args:
        episodes: the run's episodes (one method, one configuration).
        keys: the run's key columns.
        recording_paths: per episode (same order), its .rrd path relative to the run
            directory or None; None for no recordings at all.

    Returns:
        The episodes table.

    Raises:
        ValueError: ``recording_paths`` does not match ``episodes`` in length.
    """
    if recording_paths is not None and len(recording_paths) != len(episodes):
        raise ValueError(f"{len(recording_paths)} recording paths for {len(episodes)} episodes")
    paths = recording_paths if recording_paths is not None else [None] * len(episodes)
    key_row = keys.row()
    rows: list[dict[str, Any]] = []
    for ep, recording in zip(episodes, paths, strict=True):
        rec = ep.record
        ms_mean, ms_p95 = _latency_stats(ep.decision_ms)
        rows.append(
            {
                **key_row,
                "episode_seed": rec.episode_seed,
                "outcome": rec.outcome,
                "nav_time_s": rec.nav_time,
                "path_length_m": rec.path_length,
                "min_separation_m": rec.min_separation,
                "discomfort_steps": rec.discomfort_steps,
                "fallback_steps": ep.fallback_steps,
                "switches": int(ep.switches.size),
                "decision_ms_mean": ms_mean,
                "decision_ms_p95": ms_p95,
                "steps": rec.length,
                "recording": None if recording is None else str(recording),
                "recording_id": episode_recording_id(keys.run_id, keys.scenario, keys.method, rec.episode_seed),
            }
        )
    return pl.DataFrame(rows, schema=EPISODES_SCHEMA, orient="row").sort("episode_seed")


def _admissible(ep: EvalEpisode) -> NDArray[np.int16]:
    """The filter's admitted-action counts of an episode, −1 without the filter."""
    return np.full(ep.record.length, -1, dtype=np.int16) if ep.admissible is None else ep.admissible


def _nan_to_null(values: NDArray[np.floating]) -> pl.Series:
    return pl.Series(values=np.asarray(values, dtype=np.float64), dtype=pl.Float64, nan_to_null=True)


def steps_frame(episodes: Sequence[EvalEpisode], keys: RunKeys) -> pl.DataFrame:
    """One row per decision of every episode with :data:`STEPS_SCHEMA`, sorted by (episode_seed, step).

    Args:
        episodes: the run's episodes.
        keys: the run's key columns (as in :func:`episodes_frame`).

    Returns:
        The steps table; NaN detector values (no LDM, no ensemble) become null.
    """
    if not episodes:
        return STEPS_SCHEMA.to_frame()
    lengths = np.array([ep.record.length for ep in episodes])
    # Concatenate every episode's arrays first: one frame of Σ T rows instead of one per episode.
    steps = np.concatenate([np.arange(n) for n in lengths])
    switch = np.zeros(steps.size, dtype=bool)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    switch[np.concatenate([ep.switches + off for ep, off in zip(episodes, offsets, strict=True)])] = True
    controllers = np.array(CONTROLLER.categories.to_list())  # indexed by Controller code
    events = np.array(EVENT.categories.to_list())  # indexed by Event code

    def cat(field: Callable[[EvalEpisode], NDArray[Any]]) -> NDArray[Any]:
        return np.concatenate([field(ep) for ep in episodes])

    return (
        pl.DataFrame(
            {
                "episode_seed": np.repeat([ep.record.episode_seed for ep in episodes], lengths),
                "step": steps,
                "time_s": steps * np.repeat([ep.record.dt for ep in episodes], lengths),
                "ldm_value_nats": _nan_to_null(cat(lambda ep: ep.ldm_value)),
                "novelty": _nan_to_null(cat(lambda ep: ep.novelty)),
                "controller": controllers[cat(lambda ep: ep.controller).astype(np.int64)],
                "action": cat(lambda ep: ep.record.actions),
                "policy_action": cat(lambda ep: ep.policy_action),
                "admissible_actions": cat(_admissible),
                "filter_override": cat(lambda ep: np.zeros(ep.record.length, bool) if ep.filter_override is None else ep.filter_override),
                "switch": switch,
                "event": events[cat(lambda ep: ep.record.events).astype(np.int64)],
                "d_min_m": cat(lambda ep: ep.record.d_min),
            }
        )
        .with_columns(  # −1 marks methods without the filter
            pl.when(pl.col("admissible_actions") >= 0).then(pl.col(name)).alias(name) for name in ("admissible_actions", "filter_override")
        )
        .select(*(pl.lit(value).alias(name) for name, value in keys.row().items()), pl.all())
        .cast(STEPS_SCHEMA)
        .select(STEPS_SCHEMA.names())
        .sort("episode_seed", "step")
    )


def summarize(episodes: pl.DataFrame | pl.LazyFrame) -> pl.DataFrame:
    """The Table I summary, one row per configuration (:data:`GROUP_KEYS`), with :data:`SUMMARY_SCHEMA`.

    Works on one run or on many concatenated (e.g. :func:`scan_runs`). Rows are sorted by
    scenario, humans, method, encoder, k, novelty_threshold, run_id (nulls last; the Enums
    scenario and method in their declared order), since Polars 2 does not keep the order of
    groups.

    Args:
        episodes: rows with (at least) the :data:`EPISODES_SCHEMA` columns.

    Returns:
        The summary table.
    """
    outcome = pl.col("outcome").cast(pl.String)
    grouped = (
        episodes.lazy()
        .group_by(*GROUP_KEYS)
        .agg(
            pl.len().alias("episodes"),
            *((outcome == name).sum().alias(f"_{name}") for name in OUTCOMES),
            pl.col("nav_time_s").filter(outcome == "success").alias("_success_times"),
            pl.col("nav_time_s").filter(outcome == "success").mean().alias("nav_time_s"),
            pl.col("decision_ms_mean").mean().alias("decision_ms"),
            pl.col("decision_ms_p95").mean().alias("decision_ms_p95"),
            (pl.col("fallback_steps").sum() / pl.col("steps").sum()).alias("fallback_share"),
            pl.col("switches").mean().alias("switches"),
            pl.col("min_separation_m").mean().alias("min_separation_m"),
            (pl.col("discomfort_steps").sum() / pl.col("steps").sum()).alias("discomfort_freq"),
        )
        .collect()
    )
    # The intervals need per-group arithmetic (Wilson) and resampling (bootstrap): one row at a time.
    columns: dict[str, list[float | None]] = {}
    for name, column in (("success", "success_rate"), ("timeout", "timeout_rate"), ("collision", "collision_rate")):
        counts, totals = grouped[f"_{name}"].to_list(), grouped["episodes"].to_list()
        columns[column] = [c / n if n else None for c, n in zip(counts, totals, strict=True)]
        bounds = [wilson_interval(c, n) for c, n in zip(counts, totals, strict=True)]
        columns[f"{column}_lo"], columns[f"{column}_hi"] = [b[0] for b in bounds], [b[1] for b in bounds]
    bounds = [bootstrap_mean_interval(times) for times in grouped["_success_times"].to_list()]
    columns["nav_time_s_lo"], columns["nav_time_s_hi"] = [b[0] for b in bounds], [b[1] for b in bounds]
    return (
        grouped.with_columns(pl.Series(name, values, dtype=pl.Float64) for name, values in columns.items())
        .select(pl.col(name).cast(dtype) for name, dtype in SUMMARY_SCHEMA.items())
        .sort("scenario", "humans", "method", "encoder", "k", "novelty_threshold", "run_id", nulls_last=True)
    )


# --- files ---------------------------------------------------------------------------------------


def write_parquet_atomic(df: pl.DataFrame, path: str | Path, metadata: dict[str, str]) -> Path:
    """Write ``df`` as zstd Parquet with provenance in the key-value metadata, atomically.

    Args:
        df: the table.
        path: the final file; its directory is created if missing.
        metadata: string key-value pairs, e.g. ``{MANIFEST_KEY: json.dumps(manifest)}``;
            :data:`SCHEMA_VERSION_KEY` is added unless given.

    Returns:
        The final path.
    """
    final = Path(path)
    write_parquet_bytes(df, final, compression="zstd", metadata={SCHEMA_VERSION_KEY: METRICS_SCHEMA_VERSION, **metadata})
    return final


def read_parquet_metadata(path: str | Path) -> dict[str, str]:
    """The key-value metadata of a Parquet file, without Arrow's own schema blob."""
    return {k: v for k, v in pl.read_parquet_metadata(path).items() if k != "ARROW:schema"}


def read_manifest(path: str | Path) -> dict[str, Any] | None:
    """The run manifest stored in a Parquet file's metadata, or None if it has none.

    Raises:
        CrowdlensError: the file's ``crowdlens.manifest`` value is not a JSON object.
    """
    raw = read_parquet_metadata(path).get(MANIFEST_KEY)
    if raw is None:
        return None
    try:
        manifest = json.loads(raw)
    except ValueError:
        manifest = None
    if not isinstance(manifest, dict):
        raise CrowdlensError(f"{path}: its {MANIFEST_KEY} metadata is not a JSON object; the file was not written by crowdlens")
    return manifest


def scan_runs(directory: str | Path | Sequence[str | Path]) -> pl.LazyFrame:
    """Lazily scan every ``episodes.parquet`` under ``directory`` (recursively) as one table.

    Columns follow :data:`EPISODES_SCHEMA` (missing columns are null, unknown ones are ignored)
    plus ``source_file``, the path each row was read from.

    Args:
        directory: a reports directory, one run directory, or a single episodes.parquet; or
            several of them (a file under two of them is read once).

    Raises:
        CrowdlensError: no episodes.parquet was found under one of them, or one is unreadable
            or of another :data:`METRICS_SCHEMA_VERSION`.
    """
    roots = [Path(directory)] if isinstance(directory, str | Path) else [Path(d) for d in directory]
    sources: list[Path] = []
    seen: set[Path] = set()
    for root in roots:
        found = [root] if root.is_file() else sorted(root.rglob("episodes.parquet"))
        if not found:
            raise CrowdlensError(f"no episodes.parquet under {root}; run `crowdlens evaluate` first or pass a run directory")
        for source in found:
            if (key := source.resolve()) not in seen:
                seen.add(key)
                sources.append(source)
    for source in sources:
        try:
            version = read_parquet_metadata(source).get(SCHEMA_VERSION_KEY)
        except (OSError, pl.exceptions.PolarsError) as exc:
            raise CrowdlensError(f"{source}: not a readable Parquet file ({exc})") from None
        if version != METRICS_SCHEMA_VERSION:
            # Older tables name their columns differently (issue 13 put units in the names).
            raise CrowdlensError(
                f"{source}: table schema {version or 'unknown'}, this crowdlens reads schema {METRICS_SCHEMA_VERSION}; "
                "re-run `crowdlens evaluate` for it"
            )
    return pl.scan_parquet(
        sources,
        schema=EPISODES_SCHEMA,
        missing_columns="insert",
        extra_columns="ignore",
        include_file_paths="source_file",
    )


# --- printing ------------------------------------------------------------------------------------

_COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (summary column, header, format) — headers carry the units.
    ("scenario", "scenario", "s"),
    ("humans", "humans", "d"),
    ("method", "method", "s"),
    ("encoder", "encoder", "s"),
    ("k", "k", ".2f"),
    ("novelty_threshold", "novelty_thr", ".3f"),
    ("episodes", "episodes", "d"),
    ("success_rate", "SR", ".3f"),
    ("success_rate_ci", "SR95%", ".3f"),
    ("timeout_rate", "TR", ".3f"),
    ("timeout_rate_ci", "TR95%", ".3f"),
    ("collision_rate", "CR", ".3f"),
    ("collision_rate_ci", "CR95%", ".3f"),
    ("nav_time_s", "RT[s]", ".2f"),
    ("nav_time_s_ci", "RT95%[s]", ".2f"),
    ("decision_ms", "CT[ms]", ".2f"),
    ("decision_ms_p95", "CT95[ms]", ".2f"),
    ("fallback_share", "fallback", ".3f"),
)


def _cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, fmt).replace(" ", "_")


def _row_cell(row: Mapping[str, Any], name: str, fmt: str) -> str:
    """A summary cell; ``<metric>_ci`` is the interval ``[lo,hi]`` of the metric's 95 % bounds."""
    if name.endswith("_ci"):
        low, high = row[name.removesuffix("_ci") + "_lo"], row[name.removesuffix("_ci") + "_hi"]
        return "-" if low is None or high is None else f"[{_cell(low, fmt)},{_cell(high, fmt)}]"
    return _cell(row[name], fmt)


def format_summary(summary: pl.DataFrame) -> str:
    """A fixed-width plain-text table of a summary, one line per configuration.

    Cells never contain spaces (missing values are ``-``; intervals read ``[lo,hi]``), so
    the output splits on whitespace. A run_id column is included when the summary spans several runs.

    Args:
        summary: a :func:`summarize` result.

    Returns:
        Header line plus one line per row, newline-separated, without a trailing newline.
    """
    columns = list(_COLUMNS)
    if summary.height and summary["run_id"].n_unique() > 1:
        columns.insert(0, ("run_id", "run_id", "s"))
    table = [[header for _, header, _ in columns]]
    for row in summary.iter_rows(named=True):
        table.append([_row_cell(row, name, fmt) for name, _, fmt in columns])
    widths = [max(len(line[i]) for line in table) for i in range(len(columns))]
    # Text columns align left, numbers right.
    left = [fmt == "s" for _, _, fmt in columns]
    return "\n".join(
        "  ".join(cell.ljust(w) if is_left else cell.rjust(w) for cell, w, is_left in zip(line, widths, left, strict=True)).rstrip()
        for line in table
    )


def summary_records(summary: pl.DataFrame) -> list[dict[str, Any]]:
    """The summary as JSON-ready dicts (column → value; null, NaN and ±inf → None)."""
    records = summary.to_dicts()
    for record in records:
        for key, value in record.items():
            if isinstance(value, float) and not math.isfinite(value):
                record[key] = None
    return records
