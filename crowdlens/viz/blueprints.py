"""The Rerun blueprints (viewer layouts) of crowdlens episode recordings.

One layout fits every episode because all recordings share the entity paths and timelines
written by ``crowdlens.viz.rerun_log``: the top-down scene under ``/world``, the detector
plots under ``/metrics``, the event log under ``/events`` and the per-step table under
``/step_info``.
"""

from __future__ import annotations

from pathlib import Path

import rerun.blueprint as rrb

from crowdlens.provenance import atomic_write_bytes

APPLICATION_ID = "crowdlens"
"""Application id of every crowdlens recording; the viewer applies blueprints per application id."""
BLUEPRINT_FILE = "crowdlens.rbl"
"""File name of the blueprint saved beside a directory of episode recordings."""


def episode_blueprint(*, half_extent: float = 6.0, playback_fps: float = 4.0) -> rrb.Blueprint:
    """The default layout of an episode recording.

    Left (2/3 of the width): the top-down scene (origin ``/world``, world frame, y up thanks to
    the flip logged on ``/world/scene``). Right: the detector time series (``/metrics``) above
    tabs holding the event log (``/events``) and the per-step table (``/step_info``).

    Args:
        half_extent: half the side of the square shown by the top-down view (m), centred on the
            world origin. 6 m covers the circle-crossing arena (radius 4 m) with room for the goals.
        playback_fps: steps per second of real-time playback on the ``step`` timeline (1 / dt;
            4 for dt = 0.25 s).

    Returns:
        The blueprint; embed it in one recording (``write_episode_recording(..., blueprint=...)``)
        or save it once for a directory with :func:`save_blueprint`.
    """
    bounds = rrb.VisualBounds2D(x_range=[-half_extent, half_extent], y_range=[-half_extent, half_extent])
    scene = rrb.Spatial2DView(origin="/world", name="Top-down", visual_bounds=bounds)
    plots = rrb.TimeSeriesView(origin="/metrics", name="Risk detector")
    events = rrb.TextLogView(origin="/events", name="Events")
    steps = rrb.DataframeView(origin="/step_info", name="Steps", query=rrb.archetypes.DataframeQuery(timeline="step"))
    return rrb.Blueprint(
        rrb.Horizontal(scene, rrb.Vertical(plots, rrb.Tabs(events, steps), row_shares=[3, 2]), column_shares=[2, 1]),
        rrb.TimePanel(timeline="step", fps=playback_fps, state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def save_blueprint(directory: str | Path, *, blueprint: rrb.Blueprint | None = None, application_id: str = APPLICATION_ID) -> Path:
    """Save the blueprint once as ``crowdlens.rbl`` in ``directory`` (atomically).

    Opening the .rbl together with the episode files (``rerun DIR/*.rrd DIR/crowdlens.rbl``)
    applies it to every recording of the application id, which saves embedding it per file.

    Args:
        directory: the directory of episode recordings; created if missing.
        blueprint: the layout; ``episode_blueprint()`` when None.
        application_id: the recordings' application id.

    Returns:
        The path of the written .rbl file.
    """
    # Encoded in memory and written by crowdlens, not by Rerun's file sink, which blocks for good
    # when a write fails (crowdlens.rrd); this is the encoder `save(default_blueprint=…)` uses.
    from rerun.blueprint.api import create_in_memory_blueprint

    final = Path(directory) / BLUEPRINT_FILE
    encoded = create_in_memory_blueprint(application_id=application_id, blueprint=blueprint or episode_blueprint())
    atomic_write_bytes(final, encoded.drain_as_bytes())
    return final
