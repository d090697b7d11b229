"""The report's figures (paper Figs. 3–5, Table III) as matplotlib figures, saved reproducibly.

Figures are built on ``matplotlib.figure.Figure`` directly (no pyplot, so no global figure
state and no backend choice) under a fixed style, and :func:`save_png` writes them without
the "Software" metadata: the same data gives byte-identical PNG files. Inputs are the small
records below, filled by ``crowdlens.viz.report``. Units: rates are fractions (plotted as %),
times in seconds, positions in metres in the world frame.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib as mpl
import numpy as np
from matplotlib import style as mpl_style
from matplotlib.axes import Axes
from matplotlib.collections import PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch
from matplotlib.typing import RcKeyType
from numpy.typing import NDArray

from crowdlens.provenance import atomic_path

STYLE: dict[RcKeyType, object] = {
    "font.size": 8.0,
    "axes.titlesize": 9.0,
    "axes.labelsize": 8.0,
    "legend.fontsize": 7.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "savefig.dpi": 120,
    "figure.dpi": 120,
    "path.simplify": False,
}
"""rcParams applied over matplotlib's defaults (a user's matplotlibrc does not leak in)."""

OUTCOME_COLORS = {"success": "#2ca02c", "timeout": "#e6c229", "collision": "#d62728"}
"""Fig. 3: green success, yellow timeout, red collision."""
DETECTOR_COLORS = {"ldm": "#1f77b4", "esm": "#ff7f0e", "default": "#2ca02c", "filter": "#9467bd"}
"""Figs. 4–5: the paper's LDM detector blue, the ensemble novelty estimator orange (as in the
paper); the default LDM's gate green and its filter purple."""
LATENT_COLORS = {"train": "#2ca02c", "with": "#1f77b4", "without": "#d62728"}
"""Table III latent panel: training data green, with LDM blue, without LDM red (as in the paper)."""
HUMAN_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")


@contextmanager
def _style() -> Iterator[None]:
    # style "default" resets every rcParam except the backend-related ones.
    with mpl_style.context("default"), mpl.rc_context(rc=STYLE):
        yield


def save_png(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as PNG atomically, without metadata that varies between matplotlib builds."""
    final = Path(path)
    with _style(), atomic_path(final) as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})
    return final


# --- Fig. 3: outcome bars ------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class OutcomeBar:
    """One method's outcome shares in one setting; None when the cell was not run."""

    label: str
    success: float | None
    timeout: float | None
    collision: float | None
    nav_time: float | None
    """RT (s) of the successful episodes, printed above the bar."""


@dataclass(frozen=True, kw_only=True, slots=True)
class OutcomePanel:
    title: str
    bars: tuple[OutcomeBar, ...]


def outcome_figure(panels: Sequence[OutcomePanel], *, columns: int = 3) -> Figure:
    """Fig. 3: one panel per setting, stacked success / timeout / collision bars per method."""
    with _style():
        rows = max(1, -(-len(panels) // columns))
        fig = Figure(figsize=(3.0 * columns, 2.4 * rows), layout="constrained")
        axes = fig.subplots(rows, columns, squeeze=False, sharey=True)
        for ax, panel in zip(axes.ravel(), panels, strict=False):
            x = np.arange(len(panel.bars))
            for i, bar in enumerate(panel.bars):
                if bar.success is None or bar.timeout is None or bar.collision is None:
                    ax.text(i, 50, "not run", ha="center", va="center", rotation=90, color="0.4")
                    continue
                bottom = 0.0
                for share, outcome in ((bar.success, "success"), (bar.timeout, "timeout"), (bar.collision, "collision")):
                    ax.bar(i, 100 * share, bottom=bottom, color=OUTCOME_COLORS[outcome], width=0.7)
                    bottom += 100 * share
                if bar.nav_time is not None:
                    ax.text(i, 101, f"{bar.nav_time:.1f} s", ha="center", va="bottom", fontsize=6.5)
            ax.set_xticks(x, [bar.label for bar in panel.bars])
            ax.set_xlim(-0.6, len(panel.bars) - 0.4)
            ax.set_ylim(0, 112)
            ax.set_title(panel.title)
            ax.grid(axis="x", visible=False)
        for ax in axes[:, 0]:
            ax.set_ylabel("episodes [%]")
        for ax in axes.ravel()[len(panels) :]:
            ax.set_visible(False)
        handles = [Patch(color=c, label=o) for o, c in OUTCOME_COLORS.items()]
        fig.legend(handles=handles, loc="outside lower center", ncols=3)
    return fig


# --- Figs. 4–5: safety–efficiency plane ----------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class CurvePoint:
    label: str
    """Annotation beside the point (k or the novelty threshold)."""
    cr: float
    rt: float


@dataclass(frozen=True, kw_only=True, slots=True)
class Curve:
    name: str
    color: str
    points: tuple[CurvePoint, ...]
    """In the order of the threshold sweep; drawn as a line through them."""


@dataclass(frozen=True, kw_only=True, slots=True)
class Marker:
    """A single reference point (Force, vanilla CQL; ours or the paper's)."""

    name: str
    cr: float
    rt: float
    color: str
    marker: str
    hollow: bool = False
    """Hollow markers are the paper's numbers."""


@dataclass(frozen=True, kw_only=True, slots=True)
class TradeoffPanel:
    title: str
    curves: tuple[Curve, ...]
    markers: tuple[Marker, ...]
    cr_level: float | None = None
    """A horizontal reference line (the paper's CR = 2 %)."""


def uncluttered(xy: NDArray[np.float64], *, min_dx: float, min_dy: float) -> list[bool]:
    """Which of the points ``xy`` (n, 2), in order, get a label: a point is skipped when an
    earlier labelled point lies closer than ``min_dx`` in x and ``min_dy`` in y (overlapping text)."""
    placed: list[NDArray[np.float64]] = []
    keep = []
    for point in xy:
        clear = all(abs(point[0] - q[0]) >= min_dx or abs(point[1] - q[1]) >= min_dy for q in placed)
        keep.append(clear)
        if clear:
            placed.append(point)
    return keep


def _label_points(ax: Axes, curves: Sequence[Curve]) -> None:
    """Each curve point's threshold label, leaving out those that would overprint an earlier one
    (the tables list every point). Distances are in axes fractions, so the limits must be final."""
    points = [(curve, p) for curve in curves for p in curve.points]
    if not points:
        return
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    xy = np.array([((p.rt - x0) / (x1 - x0), (100 * p.cr - y0) / (y1 - y0)) for _, p in points])
    for (curve, p), keep in zip(points, uncluttered(xy, min_dx=0.09, min_dy=0.035), strict=True):
        if keep:
            ax.annotate(p.label, (p.rt, 100 * p.cr), textcoords="offset points", xytext=(4, 3), fontsize=6, color=curve.color)


def tradeoff_figure(panels: Sequence[TradeoffPanel]) -> Figure:
    """Figs. 4–5: CR (y, %) against RT (x, s), one panel per crowd size."""
    with _style():
        fig = Figure(figsize=(4.6 * len(panels), 4.4), layout="constrained")
        axes = fig.subplots(1, len(panels), squeeze=False)[0]
        for ax, panel in zip(axes, panels, strict=True):
            for curve in panel.curves:
                if not curve.points:
                    continue
                rt = [p.rt for p in curve.points]
                cr = [100 * p.cr for p in curve.points]
                ax.plot(rt, cr, "-o", color=curve.color, label=curve.name, markersize=4, linewidth=1.2)
            for m in panel.markers:
                face = "none" if m.hollow else m.color
                ax.plot(
                    [m.rt],
                    [100 * m.cr],
                    linestyle="none",
                    marker=m.marker,
                    markersize=7,
                    markerfacecolor=face,
                    markeredgecolor=m.color,
                    label=m.name,
                )
            if panel.cr_level is not None:
                ax.axhline(100 * panel.cr_level, color="0.5", linestyle=":", linewidth=0.8, label=f"CR = {100 * panel.cr_level:g} %")
            ax.set_xlabel("RT: navigation time of successful episodes [s]")
            ax.set_ylabel("CR: collision rate [%]")
            ax.set_title(panel.title)
            top = max([100 * m.cr for m in panel.markers] + [100 * p.cr for c in panel.curves for p in c.points] + [2.0])
            ax.set_ylim(-0.04 * top, 1.12 * top)
            _label_points(ax, panel.curves)
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=2)  # below: never hides a point
    return fig


# --- detectors: ROC curves ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class RocCurve:
    """One detector's ROC curve (false- and true-positive rates) and its AUROC."""

    name: str
    fpr: NDArray[np.float64]
    tpr: NDArray[np.float64]
    auroc: float


@dataclass(frozen=True, kw_only=True, slots=True)
class RocPanel:
    title: str
    curves: tuple[RocCurve, ...]


def roc_figure(panels: Sequence[RocPanel]) -> Figure:
    """One ROC panel per horizon: every detector's curve, the chance diagonal, AUROC in the legend."""
    with _style():
        fig = Figure(figsize=(4.6 * len(panels), 4.6), layout="constrained")
        axes = fig.subplots(1, len(panels), squeeze=False)[0]
        for ax, panel in zip(axes, panels, strict=True):
            ax.plot([0, 1], [0, 1], color="0.6", linestyle=":", linewidth=0.8)
            for curve in panel.curves:
                ax.plot(curve.fpr, curve.tpr, linewidth=1.4, label=f"{curve.name} ({curve.auroc:.2f})")
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.01)
            ax.set_aspect("equal")
            ax.set_xlabel("false-positive rate (share of safe decisions flagged)")
            ax.set_ylabel("true-positive rate (share of risky decisions flagged)")
            ax.set_title(panel.title)
            ax.legend(loc="lower right", fontsize="small", title="detector (AUROC)")
    return fig


# --- Table III: trajectories and latent paths ----------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class AgentPath:
    """One agent's positions over an episode."""

    xy: NDArray[np.float64]
    """(T + 1, 2) positions, m."""
    radius: float
    goal: NDArray[np.float64] | None
    """(2,) the goal drawn as a star, or None."""


@dataclass(frozen=True, kw_only=True, slots=True)
class TrajectoryPanel:
    title: str
    robot: AgentPath
    fallback: NDArray[np.bool_]
    """(T + 1,) whether the fallback controlled the robot at each state (shaded grey)."""
    humans: tuple[AgentPath, ...]
    dt: float | None
    """Seconds per step, for the time labels; None labels steps."""


def _time_labels(ax: Axes, xy: NDArray[np.float64], dt: float | None, every_s: float = 2.0) -> None:
    stride = max(1, int(round(every_s / dt))) if dt else 8
    for step in range(0, len(xy), stride):
        text = f"{step * dt:g}" if dt else str(step)
        ax.annotate(
            text,
            xy[step],
            textcoords="offset points",
            xytext=(4, 4),
            fontsize=6,
            color="0.1",
            bbox={"boxstyle": "round,pad=0.1", "facecolor": "white", "edgecolor": "none", "alpha": 0.7},
        )


def trajectories_figure(panels: Sequence[TrajectoryPanel]) -> Figure:
    """Table III, left: agents' circles along their paths; the robot black, grey where in fallback."""
    with _style():
        fig = Figure(figsize=(4.2 * len(panels), 4.4), layout="constrained")
        axes = fig.subplots(1, len(panels), squeeze=False)[0]
        everything = [p.robot.xy for p in panels] + [h.xy for p in panels for h in p.humans]
        stacked = np.concatenate(everything) if everything else np.zeros((1, 2))
        lo, hi = stacked.min(axis=0) - 0.8, stacked.max(axis=0) + 0.8
        for ax, panel in zip(axes, panels, strict=True):
            for i, human in enumerate(panel.humans):
                color = HUMAN_COLORS[i % len(HUMAN_COLORS)]
                circles = [Circle((float(x), float(y)), human.radius) for x, y in human.xy]
                ax.add_collection(PatchCollection(circles, facecolor="none", edgecolor=color, linewidth=0.5, alpha=0.55))
                ax.plot(human.xy[:, 0], human.xy[:, 1], color=color, linewidth=0.6)
                if human.goal is not None:
                    ax.plot(*human.goal, marker="*", color=color, markersize=8, linestyle="none")
            robot = panel.robot
            circles = [Circle((float(x), float(y)), robot.radius) for x, y in robot.xy]
            faces = np.where(panel.fallback[: len(circles)], "0.6", "none")
            ax.add_collection(PatchCollection(circles, facecolor=list(faces), edgecolor="black", linewidth=0.6, alpha=0.8))
            ax.plot(robot.xy[:, 0], robot.xy[:, 1], color="black", linewidth=0.8)
            if robot.goal is not None:
                ax.plot(*robot.goal, marker="*", color="black", markersize=10, linestyle="none")
            _time_labels(ax, robot.xy, panel.dt)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_title(panel.title)
    return fig


@dataclass(frozen=True, kw_only=True, slots=True)
class LatentPath:
    label: str
    xy: NDArray[np.float64]
    """(T, 2) t-SNE coordinates of the episode's latents, in step order."""
    color: str
    fallback: NDArray[np.bool_] | None = None
    """(T,) steps in fallback, drawn with grey centres; None for none."""


def latent_figure(train_xy: NDArray[np.float64] | None, paths: Sequence[LatentPath], *, dt: float | None) -> Figure:
    """Table III, right: the episodes' latent paths over the training latents in a t-SNE map."""
    with _style():
        fig = Figure(figsize=(4.6, 4.4), layout="constrained")
        ax = fig.subplots()
        if train_xy is not None and len(train_xy):
            ax.scatter(train_xy[:, 0], train_xy[:, 1], s=3, color=LATENT_COLORS["train"], alpha=0.35, linewidths=0, label="training data")
        for path in paths:
            ax.plot(path.xy[:, 0], path.xy[:, 1], "-o", color=path.color, markersize=2.5, linewidth=0.9, label=path.label)
            if path.fallback is not None and path.fallback.any():
                marked = path.xy[path.fallback[: len(path.xy)]]
                ax.plot(marked[:, 0], marked[:, 1], "o", color="0.55", markersize=2.0, linestyle="none")
            ax.plot(*path.xy[0], marker="s", color=path.color, markersize=5, linestyle="none")
            ax.plot(*path.xy[-1], marker="X", color=path.color, markersize=6, linestyle="none")
            _time_labels(ax, path.xy, dt, every_s=4.0)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title("policy latents (t-SNE); square: start, X: end")
        ax.legend(loc="best")
    return fig
