"""Observations: the joint state and CrowdNav's ego-centric transform.

World frame: x right, y up, metres. The robot's full state row is
(px, py, vx, vy, radius, gx, gy, v_pref, theta); a human's observable row is
(px, py, vx, vy, radius).
"""

from __future__ import annotations

import enum
import typing
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

ROBOT_FIELDS: tuple[str, ...] = ("px", "py", "vx", "vy", "radius", "gx", "gy", "v_pref", "theta")
HUMAN_FIELDS: tuple[str, ...] = ("px", "py", "vx", "vy", "radius")
EGO_FIELDS: tuple[str, ...] = (
    "dg",
    "v_pref",
    "theta",
    "radius",
    "vx",
    "vy",
    "px1",
    "py1",
    "vx1",
    "vy1",
    "radius1",
    "da",
    "radius_sum",
)


class RobotField(enum.IntEnum):
    """Columns of a robot full-state row (world frame)."""

    PX = 0
    PY = 1
    VX = 2
    VY = 3
    RADIUS = 4
    GX = 5
    GY = 6
    V_PREF = 7
    THETA = 8


class HumanField(enum.IntEnum):
    """Columns of a human observable-state row (world frame); the robot's first five match."""

    PX = 0
    PY = 1
    VX = 2
    VY = 3
    RADIUS = 4


Rows = TypeVar("Rows", bound=np.ndarray[Any, Any])


def position(rows: Rows) -> Rows:
    """(…, 2) positions (m) of robot or human rows (…, ≥ 5)."""
    return rows[..., RobotField.PX : RobotField.PY + 1]  # type: ignore[return-value]


def velocity(rows: Rows) -> Rows:
    """(…, 2) velocities (m/s) of robot or human rows."""
    return rows[..., RobotField.VX : RobotField.VY + 1]  # type: ignore[return-value]


def radius(rows: Rows) -> Rows:
    """(…,) radii (m) of robot or human rows."""
    return rows[..., RobotField.RADIUS]  # type: ignore[return-value]


def goal(robot: Rows) -> Rows:
    """(…, 2) goal positions (m) of robot rows (…, 9)."""
    return robot[..., RobotField.GX : RobotField.GY + 1]  # type: ignore[return-value]


def v_pref(robot: Rows) -> Rows:
    """(…,) preferred speeds (m/s) of robot rows (…, 9)."""
    return robot[..., RobotField.V_PREF]  # type: ignore[return-value]


SELF_DIM = 6
"""The first six ego features describe the robot; the remaining seven one human."""
EGO_DIM = len(EGO_FIELDS)


@dataclass(frozen=True, slots=True)
class JointObservation:
    """What the robot observes at one step, batched over B episodes.

    Attributes:
        robot: (B, 9) robot full state, world frame.
        humans: (B, N, 5) humans' observable states, world frame; padded rows are zero.
        human_mask: (B, N) True for real humans, False for padding.
    """

    robot: NDArray[np.float64]
    humans: NDArray[np.float64]
    human_mask: NDArray[np.bool_]

    @property
    def batch_size(self) -> int:
        return int(self.robot.shape[0])

    def rows(self, keep: NDArray[np.bool_]) -> JointObservation:
        """The observation of the episodes where ``keep`` (B,) is True."""
        return JointObservation(robot=self.robot[keep], humans=self.humans[keep], human_mask=self.human_mask[keep])


def goal_heading(robot: NDArray[np.floating]) -> NDArray[np.float64]:
    """(…,) world angle (rad) of the robot→goal direction: the ego frame's x axis."""
    robot = np.asarray(robot, dtype=np.float64)
    to_goal = goal(robot) - position(robot)
    return np.arctan2(to_goal[..., 1], to_goal[..., 0])


def ego_rows(robot: NDArray[np.floating], humans: NDArray[np.floating]) -> NDArray[np.floating]:
    """CrowdNav's ``rotate``: (…, 9) robot states and (…, N, 5) humans → (…, N, 13) ego rows.

    The frame's origin is the robot and its x axis points from the robot to its goal.
    Features, in order: dg (distance to goal), v_pref, theta (0: holonomic), radius, robot
    velocity (2, rotated), human position relative to the robot (2, rotated), human
    velocity (2, rotated), human radius, robot–human centre distance, radius sum.
    Works on numpy float32 or float64 arrays; the dtype of ``robot`` is kept.
    """
    dtype = np.result_type(robot.dtype, np.float32)
    robot = robot.astype(dtype, copy=False)
    humans = humans.astype(dtype, copy=False)
    px, py, vx, vy, radius, gx, gy, v_pref = (robot[..., k] for k in range(8))
    dx, dy = gx - px, gy - py
    rot = np.arctan2(dy, dx)
    cos, sin = np.cos(rot)[..., None], np.sin(rot)[..., None]  # (…, 1) broadcast over humans
    out = np.empty(humans.shape[:-1] + (EGO_DIM,), dtype=dtype)
    out[..., 0] = np.hypot(dx, dy)[..., None]
    out[..., 1] = v_pref[..., None]
    out[..., 2] = 0.0  # holonomic: heading is not a state variable
    out[..., 3] = radius[..., None]
    out[..., 4] = vx[..., None] * cos + vy[..., None] * sin
    out[..., 5] = vy[..., None] * cos - vx[..., None] * sin
    rel_x = humans[..., 0] - px[..., None]
    rel_y = humans[..., 1] - py[..., None]
    out[..., 6] = rel_x * cos + rel_y * sin
    out[..., 7] = rel_y * cos - rel_x * sin
    out[..., 8] = humans[..., 2] * cos + humans[..., 3] * sin
    out[..., 9] = humans[..., 3] * cos - humans[..., 2] * sin
    out[..., 10] = humans[..., 4]
    out[..., 11] = np.hypot(rel_x, rel_y)
    out[..., 12] = radius[..., None] + humans[..., 4]
    return out


ObservationKind = typing.Literal["ego", "joint"]
OBSERVATION_KINDS: tuple[ObservationKind, ...] = typing.get_args(ObservationKind)
OBSERVATION_BOUND = 100.0
"""|feature| bound of the Gymnasium observation space: every feature is a distance (m) or a speed
(m/s) of a ~10 m scene, so finite bounds hold with a wide margin."""


def observation_shape(n_humans: int, kind: ObservationKind) -> tuple[int, ...]:
    """The shape of one observation: ``ego`` (N, 13); ``joint`` (9 + 5N,)."""
    if kind == "ego":
        return (n_humans, EGO_DIM)
    if kind == "joint":
        return (len(ROBOT_FIELDS) + len(HUMAN_FIELDS) * n_humans,)
    raise ValueError(f"unknown observation {kind!r}; choose one of {', '.join(OBSERVATION_KINDS)}")


def observation_array(
    robot: NDArray[np.floating], humans: NDArray[np.floating], kind: ObservationKind, mask: NDArray[np.bool_] | None = None
) -> NDArray[np.float32]:
    """The observations of the Gymnasium env and of the dataset exports, float32.

    Args:
        robot: (B, 9) robot states, world frame.
        humans: (B, N, 5) humans' observable states, world frame.
        kind: ``ego`` — (B, N, 13) :func:`ego_rows`, the paper's network input, invariant to where
            the scene is; ``joint`` — (B, 9 + 5N) the robot's row then the humans' rows, world
            frame, lossless (ego rows derive from it).
        mask: (B, N) real humans; the rows of padding humans are zeros. None: all real.

    Returns:
        (B, *observation_shape(N, kind)) float32.
    """
    if mask is None:
        mask = np.ones(humans.shape[:2], dtype=bool)
    if kind == "ego":
        return np.where(mask[..., None], ego_rows(robot, humans), 0.0).astype(np.float32)
    if kind == "joint":
        flat = np.where(mask[..., None], humans, 0.0).reshape(len(robot), -1)
        return np.concatenate([robot, flat], axis=1).astype(np.float32)
    raise ValueError(f"unknown observation {kind!r}; choose one of {', '.join(OBSERVATION_KINDS)}")
