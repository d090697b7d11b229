"""The networks' input: CrowdNav's ego-centric rows of world-frame states, as torch tensors.

Training (whole datasets) and evaluation (one batch of observations per step) build the input
with the same function, so a policy sees exactly what it was trained on.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from crowdlens.sim.observe import EGO_DIM, SELF_DIM, ego_rows

HUMAN_DIM = EGO_DIM - SELF_DIM
"""Human features per ego row (7); the first ``SELF_DIM`` (6) describe the robot."""


def ego_tensor(robot: NDArray[np.floating], humans: NDArray[np.floating], mask: NDArray[np.bool_]) -> Tensor:
    """Ego rows (…, N, 13) float32 of world-frame states, padding rows zeroed.

    Args:
        robot: (…, 9) robot full states, world frame (``crowdlens.sim.observe.RobotField``).
        humans: (…, N, 5) humans' observable states, world frame.
        mask: (…, N) True for real humans.
    """
    rows = ego_rows(robot.astype(np.float32), humans.astype(np.float32))
    # Padding rows are garbage after the transform; zero them so nothing non-finite survives.
    rows = np.where(mask[..., None], rows, 0.0).astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(rows))
