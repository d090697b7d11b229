"""Top-down RGB frames of a crowd scene (robot, humans, goals, fallback marker) on a matplotlib Agg canvas.

Used by the Gymnasium env's ``render_mode="rgb_array"`` and by ``crowdlens render`` (videos of
recorded episodes). The world frame is drawn with x right and y up, in metres. One
:class:`FrameRenderer` keeps its figure and artists and moves them frame to frame, so a frame
costs a canvas redraw (a few ms) rather than a new figure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from numpy.typing import NDArray

ROBOT_COLOR = "#1f77b4"
"""The robot while the policy drives (the recordings' blue)."""
FALLBACK_COLOR = "#ff7f0e"
"""The robot while the social-force fallback drives (the recordings' orange), with a ring."""
HUMAN_COLOR = "#2ca02c"
STATIC_HUMAN_COLOR = "#7f7f7f"
GOAL_COLOR = "#00aa00"
SCENE_COLORS = (ROBOT_COLOR, FALLBACK_COLOR, HUMAN_COLOR, STATIC_HUMAN_COLOR, GOAL_COLOR, "#ffffff", "#000000")
"""Every colour a frame is drawn in (anti-aliased edges blend them with white)."""
FRAME_PIXELS = 480
"""Frames are square, FRAME_PIXELS on a side (even, as H.264 with yuv420p needs)."""
HALF_EXTENT_M = 6.0
"""Default half width of the drawn square around the origin (the scenarios fit in ±5.5 m)."""


@dataclass(frozen=True, slots=True)
class SceneFrame:
    """One state of an episode, world frame (m).

    Attributes:
        robot_xy: (2,) robot position.
        robot_radius: robot radius.
        robot_goal: (2,) the robot's goal.
        humans_xy: (N, 2) human positions.
        human_radii: (N,) human radii.
        human_static: (N,) humans that never move (drawn grey).
        human_goals: (N, 2) the humans' hidden goals (drawn faint), or None.
        fallback: the fallback controller takes this state's decision (marker drawn).
        caption: a line of text at the top (e.g. ``t = 3.25 s``).
    """

    robot_xy: NDArray[np.float64]
    robot_radius: float
    robot_goal: NDArray[np.float64]
    humans_xy: NDArray[np.float64]
    human_radii: NDArray[np.float64]
    human_static: NDArray[np.bool_]
    human_goals: NDArray[np.float64] | None = None
    fallback: bool = False
    caption: str = ""


class FrameRenderer:
    """Draws :class:`SceneFrame` values as (H, W, 3) uint8 RGB arrays, reusing one figure.

    Args:
        n_humans: humans per frame (fixed for one renderer).
        half_extent: half width (m) of the square shown around ``center``.
        center: (x, y) of the view's centre (m).
        pixels: frame width and height.
    """

    def __init__(
        self, n_humans: int, *, half_extent: float = HALF_EXTENT_M, center: tuple[float, float] = (0.0, 0.0), pixels: int = FRAME_PIXELS
    ) -> None:
        dpi = 100
        self._figure = Figure(figsize=(pixels / dpi, pixels / dpi), dpi=dpi)
        self._canvas = FigureCanvasAgg(self._figure)
        ax = self._figure.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_xlim(center[0] - half_extent, center[0] + half_extent)
        ax.set_ylim(center[1] - half_extent, center[1] + half_extent)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_facecolor("white")
        self._humans = [Circle((0.0, 0.0), 0.3, color=HUMAN_COLOR, alpha=0.8) for _ in range(n_humans)]
        self._robot = Circle((0.0, 0.0), 0.3, color=ROBOT_COLOR, zorder=3)
        self._ring = Circle((0.0, 0.0), 0.5, fill=False, edgecolor=FALLBACK_COLOR, linewidth=2.0, zorder=3)
        for patch in (*self._humans, self._robot, self._ring):
            ax.add_patch(patch)
        (self._human_goals,) = ax.plot([], [], marker="x", markersize=6, color=HUMAN_COLOR, alpha=0.4, linestyle="none")
        (self._goal,) = ax.plot([0.0], [0.0], marker="*", markersize=16, color=GOAL_COLOR, linestyle="none", zorder=2)
        self._caption = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", ha="left", fontsize=10)
        self._marker = ax.text(0.98, 0.98, "", transform=ax.transAxes, va="top", ha="right", fontsize=10, color=FALLBACK_COLOR)

    def draw(self, frame: SceneFrame) -> NDArray[np.uint8]:
        """The frame as an (H, W, 3) uint8 array."""
        if len(frame.humans_xy) != len(self._humans):
            raise ValueError(f"renderer built for {len(self._humans)} humans, frame has {len(frame.humans_xy)}")
        for patch, xy, r, static in zip(self._humans, frame.humans_xy, frame.human_radii, frame.human_static, strict=True):
            patch.set_center((float(xy[0]), float(xy[1])))
            patch.set_radius(float(r))
            patch.set_color(STATIC_HUMAN_COLOR if static else HUMAN_COLOR)
        robot = (float(frame.robot_xy[0]), float(frame.robot_xy[1]))
        self._robot.set_center(robot)
        self._robot.set_radius(frame.robot_radius)
        self._robot.set_color(FALLBACK_COLOR if frame.fallback else ROBOT_COLOR)
        self._ring.set_center(robot)
        self._ring.set_radius(frame.robot_radius + 0.2)
        self._ring.set_visible(frame.fallback)
        self._goal.set_data([float(frame.robot_goal[0])], [float(frame.robot_goal[1])])
        goals = frame.human_goals if frame.human_goals is not None else np.zeros((0, 2))
        self._human_goals.set_data(goals[:, 0], goals[:, 1])
        self._caption.set_text(frame.caption)
        self._marker.set_text("fallback" if frame.fallback else "")
        self._canvas.draw()  # type: ignore[no-untyped-call]
        rgba = np.asarray(self._canvas.buffer_rgba())  # type: ignore[no-untyped-call]
        return np.ascontiguousarray(rgba[..., :3])
