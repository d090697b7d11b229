"""Episode recordings: one Rerun .rrd per evaluation episode, written in columns after the fact.

Layout of a recording (world frame: x right, y up, metres; times in seconds). Timelines:
``step`` (sequence) and ``sim_time`` (duration, step·dt). Scene step k shows state k, the state
in which decision k is taken (k = 0…T for an episode of T steps, T being the final state);
metrics and step info exist for the decisions k = 0…T−1.

==========================  =========================================================================
entity                      content
==========================  =========================================================================
``/world/scene``            static ``Transform3D(scale=[1, -1, 1])``: the 2D view draws y up
``/world/scene/agents``     per state: ``Points2D`` robot (instance 0, label ``robot``, coloured by
                            the controller in charge: blue policy, orange fallback) and humans
                            (``h1``…``hN``; static humans grey) with their radii; ``Arrows2D``
                            velocities (m/s, drawn as the motion in 1 s); ``LineStrips2D`` the
                            robot's path so far, one strip per stretch driven by one controller
``/world/scene/goals``      static ``Points2D``: the robot's goal (``goal``) and the humans' hidden
                            goals (``g1``…, dimmed)
``/metrics/ldm``            ``Scalars`` [G(h_k, π(s_k)), δ] (nats) with ``SeriesLines`` names G, δ
``/metrics/ldm/switch``     ``Scalars`` G at each controller switch, drawn as ``SeriesPoints`` crosses
``/metrics/novelty``        ``Scalars`` [novelty, threshold]; ``…/novelty/switch`` as above when the
                            episode has an ensemble but no LDM
``/events``                 ``TextLog``: one line per switch (and at k = 0 if the episode starts in
                            fallback), one line at k = T with the outcome
``/step_info``              ``AnyValues`` per decision: controller (``policy`` / ``fallback``),
                            action (−1: continuous command), policy_action, switch, event, d_min_m;
                            with the LDM filter also admissible_actions and filter_override
``/__properties``           the recording name and the ``episode`` properties (method, scenario, …)
==========================  =========================================================================

Series are written only at the steps where they are finite (no LDM: no ``/metrics/ldm``).
Each chunk costs about 3 KiB of fixed overhead and each column about 1 KiB in the file, so
the layout keeps entities few and writes per-step constants (radii, labels, series styles) as
columns of the one temporal chunk instead of separate static chunks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

from crowdlens.eval.metrics import CONTROLLER, EVENT
from crowdlens.eval.records import Controller, EvalEpisode
from crowdlens.rrd import memory_recording, write_rrd
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.sim.observe import HUMAN_FIELDS, goal, position
from crowdlens.viz.blueprints import APPLICATION_ID

# The same names as the steps table's Enums, indexed by Controller / Event code.
_CONTROLLER_NAMES = tuple(CONTROLLER.categories.to_list())
_EVENT_NAMES = tuple(EVENT.categories.to_list())
# Robot colour per controller: blue while the policy drives, orange while social force does
# (the paper's Table III shades the robot during interventions).
_CONTROLLER_COLORS = np.array([[31, 119, 180, 255], [255, 127, 14, 255]], dtype=np.uint8)
_HUMAN_PALETTE = np.array(
    [[44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207]],
    dtype=np.uint8,
)
_STATIC_HUMAN_COLOR = np.array([127, 127, 127], dtype=np.uint8)
_GOAL_COLOR = [0, 170, 0, 255]
_SWITCH_COLOR = np.array([255, 215, 0, 255], dtype=np.uint8)
_LEVEL_BY_OUTCOME = {"success": "INFO", "timeout": "WARN", "collision": "ERROR"}


@dataclass(frozen=True, slots=True)
class EpisodeRecording:
    """What :func:`read_episode_recording` gets back from an episode .rrd.

    Attributes:
        application_id: the recording's application id.
        recording_id: the recording id given when it was written.
        name: the recording's display name, e.g. ``cql-ldm circle s7: success``.
        properties: the ``episode`` recording properties (field → value).
        steps: one row per decision, see :func:`read_episode_steps`.
        events: the ``/events`` text log: step, sim_time (s), level, text.
    """

    application_id: str
    recording_id: str
    name: str | None
    properties: dict[str, Any]
    steps: pl.DataFrame
    events: pl.DataFrame


def episode_properties(ep: EvalEpisode) -> dict[str, Any]:
    """The recording properties derived from the episode itself (units: s, m)."""
    rec = ep.record
    return {
        "method": ep.method,
        "scenario": rec.scenario,
        "seed": rec.episode_seed,
        "humans": rec.n_humans,
        "outcome": rec.outcome,
        "nav_time_s": rec.nav_time,
        "switches": int(ep.switches.size),
    }


def write_episode_recording(
    ep: EvalEpisode,
    path: str | Path,
    *,
    recording_id: str,
    properties: Mapping[str, Any] | None = None,
    application_id: str = APPLICATION_ID,
    blueprint: rrb.Blueprint | None = None,
    private_directory: bool = False,
) -> Path:
    """Write one episode as a Rerun .rrd file (atomically: a complete file or none).

    Everything per step goes in one ``send_columns`` call per entity (no per-step logging);
    only the scene transform, the goals and the properties are static. The layout is
    described in the module docstring. Costs 8–13 ms (by the hour) and about 55 KiB for a 34–40-step episode
    with 5 agents (``benchmarks/recordings.py``).

    Args:
        ep: the episode (world frame, SI units).
        path: the .rrd file to write; its directory is created if missing.
        recording_id: deterministic, unique id, e.g. ``{run_id}-{scenario}-{method}-s{seed}``;
            the viewer merges recordings with the same (application id, recording id).
        properties: extra ``episode`` properties (run_id, encoder, k, …) merged over
            :func:`episode_properties`; None values are dropped.
        application_id: Rerun application id; keep the default so one blueprint fits all.
        blueprint: a blueprint to embed as the file's default. It doubles the file (about
            +57 KiB) and adds ~4 ms, so the default None embeds nothing and the run directory
            gets one shared ``crowdlens.rbl`` (``crowdlens.viz.blueprints.save_blueprint``),
            which the viewer applies when it opens the directory.
        private_directory: the directory is this process's own staging (an evaluation's run
            directory before its rename): no stale temporaries to look for on each write.

    Returns:
        The final path.

    Raises:
        OSError: the file could not be written (a full disk …); nothing is left at ``path``.
    """
    final = Path(path)
    props = {**episode_properties(ep), **(properties or {})}
    # send_properties=False drops the automatic RecordingInfo with its wall-clock start time; the
    # name is sent explicitly below.
    with memory_recording(application_id, recording_id, blueprint=blueprint, send_properties=False) as (rec, stream):
        rec.send_recording_name(f"{ep.method} {ep.record.scenario} s{ep.record.episode_seed}: {ep.record.outcome}")
        rec.send_property("episode", rr.AnyValues(**{k: v for k, v in props.items() if v is not None}))
        _log_scene(rec, ep)
        _log_metrics(rec, ep)
        _log_events(rec, ep)
        _log_step_info(rec, ep)
        return write_rrd(rec, stream, final, private_directory=private_directory)


def _times(steps: NDArray[np.int64], dt: float) -> list[rr.TimeColumn]:
    """The ``step`` and ``sim_time`` (step·dt) index columns for the given steps."""
    # Integer nanoseconds: rerun truncates float seconds · 1e9 towards zero (0.1 s·3 → 299999999 ns).
    nanos = steps * np.int64(round(dt * 1e9))
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=nanos.astype("timedelta64[ns]"))]


def _agent_colors(static: NDArray[np.bool_], alpha: int) -> NDArray[np.uint8]:
    """(N + 1, 4) RGBA: the robot (policy colour) first, then one palette colour per human (static: grey)."""
    n = static.shape[0]
    rgb = _HUMAN_PALETTE[np.arange(n) % len(_HUMAN_PALETTE)]
    rgb[static] = _STATIC_HUMAN_COLOR
    humans = np.concatenate([rgb, np.full((n, 1), alpha, dtype=np.uint8)], axis=1)
    return np.concatenate([_CONTROLLER_COLORS[0:1], humans], axis=0)


def _trail(
    positions: NDArray[np.float64], controller: NDArray[np.int8], switches: NDArray[np.int64]
) -> tuple[pa.Array, NDArray[np.int64], NDArray[np.int64]]:
    """The robot's path so far at each state, split into one strip per controller stretch.

    Args:
        positions: (T + 1, 2) robot positions (m).
        controller: (T,) controller of each decision (segment k goes from state k to k + 1).
        switches: decisions where the controller changes.

    Returns:
        The strips of all states concatenated (an Arrow LineStrip2D array), the controller of
        each strip, and the number of strips at each of the T + 1 states (0 at state 0).
        O(T²) points in all, which stays small up to ~1000 steps (ecosystem.md §1c).
    """
    steps = controller.shape[0]
    starts = np.concatenate([[0], switches]).astype(np.int64)
    ends = np.concatenate([switches, [steps]]).astype(np.int64)
    indices: list[NDArray[np.int64]] = []
    owners: list[int] = []
    counts = np.zeros(steps + 1, dtype=np.int64)
    for state in range(1, steps + 1):
        for start, end in zip(starts, ends, strict=True):
            if start >= state:
                break
            indices.append(np.arange(start, min(end, state) + 1))
            owners.append(int(controller[start]))
            counts[state] += 1
    offsets = np.zeros(len(indices) + 1, dtype=np.int32)
    np.cumsum([len(i) for i in indices], out=offsets[1:])
    points = rr.encodings.Vec2DBatch(positions[np.concatenate(indices)]).as_arrow_array()
    # Building the Arrow list array directly: rerun's per-strip conversion of a ragged list of
    # arrays costs ~3 ms per episode, this ~0.1 ms.
    strip_type = rr.components.LineStrip2DBatch([np.zeros((1, 2))]).as_arrow_array().type
    strips = pa.ListArray.from_arrays(pa.array(offsets), points, type=strip_type)
    return strips, np.asarray(owners, dtype=np.int64), counts


def _log_scene(rec: rr.RecordingStream, ep: EvalEpisode) -> None:
    record = ep.record
    robot, humans = record.robot, record.humans  # (T+1, 9), (T+1, N, 5)
    states, n = robot.shape[0], record.n_humans
    times = _times(np.arange(states, dtype=np.int64), record.dt)
    # The 2D view is y-down; flipping y on the parent of every scene entity draws the world y up.
    rec.log("/world/scene", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)

    agents = np.concatenate([robot[:, None, : len(HUMAN_FIELDS)], humans], axis=1)  # (T+1, N+1, 5), robot first
    flat = agents.reshape(states * (n + 1), 5)  # row-major by step: (T+1)·(N+1) instances
    # The robot's colour follows the controller; the final state keeps the last decision's colour.
    controller = np.append(ep.controller, ep.controller[-1:]).astype(np.int64)  # (T+1,)
    colors = np.repeat(_agent_colors(record.human_static, 255)[None], states, axis=0)  # (T+1, N+1, 4)
    colors[:, 0] = _CONTROLLER_COLORS[controller]
    labels = ["robot", *(f"h{i + 1}" for i in range(n))] * states
    strips, strip_controllers, strip_counts = _trail(position(robot), ep.controller, ep.switches)
    agent_lengths = np.full(states, n + 1, dtype=np.int64)
    rec.send_columns(
        "/world/scene/agents",
        indexes=times,
        columns=[
            *rr.Points2D.columns(positions=flat[:, 0:2], radii=flat[:, 4], colors=colors.reshape(-1, 4), labels=labels).partition(
                agent_lengths
            ),
            # Velocity arrows (m/s) drawn as the displacement in one second.
            *rr.Arrows2D.columns(origins=flat[:, 0:2], vectors=flat[:, 2:4], colors=colors.reshape(-1, 4)).partition(agent_lengths),
            *rr.LineStrips2D.columns(strips=strips, colors=_CONTROLLER_COLORS[strip_controllers]).partition(strip_counts),
        ],
    )
    goal_labels = ["goal", *(f"g{i + 1}" for i in range(n))]
    goal_colors = _agent_colors(record.human_static, 110)
    goal_colors[0] = _GOAL_COLOR
    rec.log(
        "/world/scene/goals",
        rr.Points2D(
            np.concatenate([goal(robot[:1]), record.human_goals]),
            radii=[0.12] + [0.08] * n,
            colors=goal_colors,
            labels=goal_labels,
        ),
        static=True,
    )


def _log_series(
    rec: rr.RecordingStream,
    entity: str,
    series: list[tuple[str, NDArray[np.float64], list[int]]],
    dt: float,
) -> None:
    """Scalar series (name, (T,) values, colour) on one entity, at the steps where any is finite."""
    values = np.stack([v for _, v, _ in series], axis=1)  # (T, S)
    steps = np.flatnonzero(np.isfinite(values).any(axis=1)).astype(np.int64)
    if steps.size == 0:
        return
    count = len(series)
    lengths = np.full(steps.size, count, dtype=np.int64)
    rec.send_columns(
        entity,
        indexes=_times(steps, dt),
        columns=[
            *rr.Scalars.columns(scalars=values[steps].reshape(-1)).partition(lengths),
            # Styles per row rather than static: a static chunk would cost more than the repetition.
            *rr.SeriesLines.columns(
                names=[name for name, _, _ in series] * steps.size,
                colors=[color for _, _, color in series] * steps.size,
            ).partition(lengths),
        ],
    )


def _switch_detector(ep: EvalEpisode) -> str | None:
    """Which detector the switches are drawn on: the LDM if the episode has one, else the novelty."""
    if np.isfinite(ep.ldm_value).any():
        return "ldm"
    if np.isfinite(ep.novelty).any():
        return "novelty"
    return None


def _log_metrics(rec: rr.RecordingStream, ep: EvalEpisode) -> None:
    dt = ep.record.dt
    _log_series(rec, "/metrics/ldm", [("G", ep.ldm_value, [31, 119, 180]), ("δ", ep.delta, [214, 39, 40])], dt)
    novelty = [("novelty", ep.novelty, [148, 103, 189])]
    if math.isfinite(ep.novelty_threshold):
        novelty.append(("threshold", np.full(ep.novelty.shape, ep.novelty_threshold), [214, 39, 40]))
    if np.isfinite(ep.novelty).any():
        _log_series(rec, "/metrics/novelty", novelty, dt)
    detector = _switch_detector(ep)
    if detector is None or ep.switches.size == 0:
        return
    values = ep.ldm_value if detector == "ldm" else ep.novelty
    switches = ep.switches[np.isfinite(values[ep.switches])].astype(np.int64)
    if switches.size == 0:
        return
    count = switches.size
    rec.send_columns(
        f"/metrics/{detector}/switch",
        indexes=_times(switches, dt),
        columns=[
            *rr.Scalars.columns(scalars=values[switches]),
            *rr.SeriesPoints.columns(
                names=["switch"] * count,
                markers=["cross"] * count,
                marker_sizes=np.full(count, 8.0),
                colors=np.tile(_SWITCH_COLOR, (count, 1)),
            ),
        ],
    )


def _switch_text(ep: EvalEpisode, step: int) -> str:
    """E.g. ``t=3.25 s: LDM G=12.30 ≥ δ=10.10 → social force`` (the detector's values at ``step``)."""
    target = "social force" if ep.controller[step] == Controller.FALLBACK else "policy"
    if step == 0:
        target = f"starts with {target}"
    prefix = f"t={step * ep.record.dt:.2f} s:"
    g, delta, novelty = ep.ldm_value[step], ep.delta[step], ep.novelty[step]
    if ep.admissible is not None and math.isfinite(delta):
        return f"{prefix} LDM filter: {ep.admissible[step]} of {N_ACTIONS} actions have G < δ={delta:.2f} → {target}"
    if math.isfinite(g) and math.isfinite(delta):
        return f"{prefix} LDM G={g:.2f} {'≥' if g >= delta else '<'} δ={delta:.2f} → {target}"
    if math.isfinite(novelty) and math.isfinite(ep.novelty_threshold):
        relation = "≥" if novelty >= ep.novelty_threshold else "<"
        return f"{prefix} novelty {novelty:.3f} {relation} {ep.novelty_threshold:.3f} → {target}"
    return f"{prefix} → {target}"


def _log_events(rec: rr.RecordingStream, ep: EvalEpisode) -> None:
    record = ep.record
    steps: list[int] = []
    texts: list[str] = []
    levels: list[str] = []
    if ep.controller.size and ep.controller[0] == Controller.FALLBACK:
        steps.append(0)
        texts.append(_switch_text(ep, 0))
        levels.append("WARN")
    for step in ep.switches.tolist():
        steps.append(step)
        texts.append(_switch_text(ep, step))
        levels.append("WARN" if ep.controller[step] == Controller.FALLBACK else "INFO")
    steps.append(record.length)
    texts.append(
        f"t={record.nav_time:.2f} s: {record.outcome} after {record.length} steps "
        f"({ep.fallback_steps} in fallback, {ep.switches.size} switches, "
        f"min separation {record.min_separation:.2f} m)"
    )
    levels.append(_LEVEL_BY_OUTCOME[record.outcome])
    rec.send_columns(
        "/events",
        indexes=_times(np.asarray(steps, dtype=np.int64), record.dt),
        columns=rr.TextLog.columns(text=texts, level=levels),
    )


def _log_step_info(rec: rr.RecordingStream, ep: EvalEpisode) -> None:
    record = ep.record
    steps = np.arange(record.length, dtype=np.int64)
    switch = np.zeros(record.length, dtype=bool)
    switch[ep.switches] = True
    # The LDM filter's columns only where there is a filter (read back as nulls elsewhere).
    filter_columns: dict[str, Any] = {}
    if ep.admissible is not None and ep.filter_override is not None:
        filter_columns = {"admissible_actions": ep.admissible.astype(np.int64), "filter_override": ep.filter_override}
    rec.send_columns(
        "/step_info",
        indexes=_times(steps, record.dt),
        columns=rr.AnyValues.columns(
            controller=[_CONTROLLER_NAMES[int(c)] for c in ep.controller],
            action=record.actions.astype(np.int64),
            policy_action=ep.policy_action.astype(np.int64),
            switch=switch,
            event=[_EVENT_NAMES[int(e)] for e in record.events],
            d_min_m=record.d_min.astype(np.float64),
            **filter_columns,
        ),
    )


# --- reading back ---------------------------------------------------------------------------------


def _list_item(frame: pl.DataFrame, column: str, index: int, name: str, dtype: pl.DataType | type[pl.DataType]) -> pl.Expr:
    """Element ``index`` of a list cell (NaN → null), or a typed null column when never logged."""
    if column not in frame.columns:
        return pl.lit(None, dtype=dtype).alias(name)
    expr = pl.col(column).list.get(index, null_on_oob=True).cast(dtype)
    return (expr.fill_nan(None) if dtype.is_float() else expr).alias(name)


def _static_values(store: rr.chunk.ChunkStore, prefix: str) -> dict[str, Any]:
    """The recording properties whose columns start with ``prefix`` (one value each)."""
    static = pl.DataFrame(store.reader(index=None, contents="/__properties/**").to_arrow_table())
    values: dict[str, Any] = {}
    for column in static.columns:
        cell = static[column][0] if static.height else None
        if column.startswith(prefix) and cell is not None and len(cell):
            values[column.removeprefix(prefix)] = cell[0]
    return values


def read_episode_recording(path: str | Path) -> EpisodeRecording:
    """Read an episode .rrd back (local, without a server) through ``rr.chunk.RrdReader``.

    Args:
        path: a file written by :func:`write_episode_recording`.

    Returns:
        The ids, name and ``episode`` properties, the per-decision steps and the event log.

    Raises:
        ValueError: the file does not hold exactly one recording.
    """
    reader = rr.chunk.RrdReader(path)
    entries = reader.recordings()
    if len(entries) != 1:
        raise ValueError(f"{path}: expected one recording, found {len(entries)}")
    entry = entries[0]
    store = reader.stream(store=entry).collect()

    contents = ["/metrics/ldm", "/metrics/novelty", "/step_info", "/events"]
    timed = pl.DataFrame(store.reader(index="step", contents=contents).to_arrow_table())
    decisions = timed.filter(pl.col("/step_info:controller").is_not_null()) if "/step_info:controller" in timed.columns else timed.clear()
    steps = decisions.select(
        pl.col("step").cast(pl.Int64),
        _list_item(decisions, "/metrics/ldm:Scalars:scalars", 0, "ldm_value_nats", pl.Float64),
        _list_item(decisions, "/metrics/ldm:Scalars:scalars", 1, "delta_nats", pl.Float64),
        _list_item(decisions, "/metrics/novelty:Scalars:scalars", 0, "novelty", pl.Float64),
        _list_item(decisions, "/step_info:controller", 0, "controller", pl.String),
        _list_item(decisions, "/step_info:action", 0, "action", pl.Int64),
        _list_item(decisions, "/step_info:policy_action", 0, "policy_action", pl.Int64),
        _list_item(decisions, "/step_info:admissible_actions", 0, "admissible_actions", pl.Int64),
        _list_item(decisions, "/step_info:filter_override", 0, "filter_override", pl.Boolean),
        _list_item(decisions, "/step_info:switch", 0, "switch", pl.Boolean),
        _list_item(decisions, "/step_info:event", 0, "event", pl.String),
        _list_item(decisions, "/step_info:d_min_m", 0, "d_min_m", pl.Float64),
    ).sort("step")
    logged = timed.filter(pl.col("/events:TextLog:text").is_not_null()) if "/events:TextLog:text" in timed.columns else timed.clear()
    events = logged.select(
        pl.col("step").cast(pl.Int64),
        (pl.col("sim_time").dt.total_nanoseconds() / 1e9).alias("sim_time"),
        _list_item(logged, "/events:TextLog:level", 0, "level", pl.String),
        _list_item(logged, "/events:TextLog:text", 0, "text", pl.String),
    ).sort("step")
    return EpisodeRecording(
        application_id=str(entry.application_id),
        recording_id=str(entry.recording_id),
        name=_static_values(store, "property:RecordingInfo:").get("name"),
        properties=_static_values(store, "property:episode:"),
        steps=steps,
        events=events,
    )


def read_episode_steps(path: str | Path) -> pl.DataFrame:
    """The per-decision rows of an episode .rrd.

    Args:
        path: a file written by :func:`write_episode_recording`.

    Returns:
        One row per decision k = 0…T−1, sorted by step: step (Int64), ldm_value_nats and
        delta_nats, novelty, controller (``policy`` / ``fallback``), action, policy_action,
        admissible_actions and filter_override (the LDM filter's), switch
        (the controller differs from step k − 1), event (``none`` / ``discomfort`` / ``collision``
        / ``goal`` / ``timeout``) and d_min_m, named as in ``steps.parquet``. Values that were not
        logged (no LDM, no ensemble) are null.
    """
    return read_episode_recording(path).steps


@dataclass(frozen=True, slots=True)
class EpisodeScene:
    """The top-down scene of an episode recording, state by state (world frame, m).

    Attributes:
        positions: (T + 1, A, 2) agent positions per state k = 0…T, the robot first.
        radii: (A,) agent radii.
        goals: (A, 2) the robot's goal, then the humans' hidden goals.
        human_static: (A − 1,) humans that never move.
        fallback: (T + 1,) the fallback takes the decision of state k (the final state repeats the last).
        dt: seconds per step.
        properties: the recording's ``episode`` properties (method, scenario, seed, outcome, …).
    """

    positions: NDArray[np.float64]
    radii: NDArray[np.float64]
    goals: NDArray[np.float64]
    human_static: NDArray[np.bool_]
    fallback: NDArray[np.bool_]
    dt: float
    properties: dict[str, Any]


def read_episode_scene(path: str | Path) -> EpisodeScene:
    """Read the scene (agents, goals, controller) of an episode .rrd written by :func:`write_episode_recording`.

    Raises:
        ValueError: the file does not hold exactly one recording, or no scene.
    """
    reader = rr.chunk.RrdReader(path)
    entries = reader.recordings()
    if len(entries) != 1:
        raise ValueError(f"{path}: expected one recording, found {len(entries)}")
    store = reader.stream(store=entries[0]).collect()
    timed = pl.DataFrame(store.reader(index="step", contents=["/world/scene/agents", "/step_info"]).to_arrow_table())
    column = "/world/scene/agents:Points2D:positions"
    if column not in timed.columns:
        raise ValueError(f"{path}: no /world/scene/agents in the recording")
    states = timed.filter(pl.col(column).is_not_null()).sort("step")
    positions = np.stack([np.asarray(cell, dtype=np.float64) for cell in states[column].to_list()])  # (T+1, A, 2)
    radii = np.asarray(states["/world/scene/agents:Points2D:radii"][0], dtype=np.float64)
    colors = np.asarray(states["/world/scene/agents:Points2D:colors"][0], dtype=np.uint32)  # packed 0xRRGGBBAA
    grey = int.from_bytes(bytes([*_STATIC_HUMAN_COLOR, 255]), "big")
    controller = states["/step_info:controller"].list.first().fill_null(strategy="forward").to_list()
    static_cells = pl.DataFrame(store.reader(index=None, contents="/world/scene/goals").to_arrow_table())
    goals = np.asarray(static_cells["/world/scene/goals:Points2D:positions"][0], dtype=np.float64)
    nanos = states["sim_time"].dt.total_nanoseconds().to_numpy()
    dt = float(nanos[1] - nanos[0]) / 1e9 if len(nanos) > 1 else 0.25
    return EpisodeScene(
        positions=positions,
        radii=radii,
        goals=goals,
        human_static=colors[1:] == grey,
        fallback=np.array([c == _CONTROLLER_NAMES[Controller.FALLBACK] for c in controller], dtype=bool),
        dt=dt,
        properties=_static_values(store, "property:episode:"),
    )
