"""Robot policies with one interface: a batch of joint observations → (B, 2) velocities."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import OrcaParams, SimConfig, SocialForceParams
from crowdlens.sim.dynamics import clip_speed
from crowdlens.sim.observe import JointObservation, goal, position, radius, v_pref, velocity
from crowdlens.sim.orca import orca_velocities
from crowdlens.sim.social_force import social_force_velocities


class RobotPolicy(Protocol):
    """Maps a batch of observations to commanded robot velocities (m/s, world frame)."""

    @property
    def name(self) -> str: ...

    def __call__(self, obs: JointObservation) -> NDArray[np.float64]: ...


@dataclass(frozen=True, slots=True)
class OrcaExpert:
    """The ORCA expert robot: the robot's own RVO2-style step (CrowdNav's ORCA policy).

    The robot sees every human (position, velocity, radius); all radii it sees are padded by
    ``orca.radius_pad + safety_space``. Its preferred velocity is goal − position, clipped to v_pref.
    """

    dt: float
    orca: OrcaParams = field(default_factory=OrcaParams)
    safety_space: float = 0.0
    """Extra clearance the robot keeps (m); CrowdNav uses 0 (visible robot) or 0.15 (invisible)."""
    name: str = "orca"

    def __call__(self, obs: JointObservation) -> NDArray[np.float64]:
        robot, humans = obs.robot, obs.humans
        batch, n_agents = humans.shape[0], 1 + humans.shape[1]
        positions = np.empty((batch, n_agents, 2))
        velocities = np.empty((batch, n_agents, 2))
        radii = np.empty((batch, n_agents))
        active = np.empty((batch, n_agents), dtype=bool)
        positions[:, 0], positions[:, 1:] = position(robot), position(humans)
        velocities[:, 0], velocities[:, 1:] = velocity(robot), velocity(humans)
        radii[:, 0], radii[:, 1:] = radius(robot), radius(humans)
        active[:, 0], active[:, 1:] = True, obs.human_mask
        # Only the robot's own row matters: others' preferred velocities and speeds do not
        # enter agent 0's result, so they are left at zero.
        pref = np.zeros_like(positions)
        pref[:, 0] = clip_speed(goal(robot) - position(robot), v_pref(robot))
        max_speeds = np.zeros((batch, n_agents))
        max_speeds[:, 0] = v_pref(robot)
        new = orca_velocities(
            positions,
            velocities,
            radii,
            pref,
            max_speeds,
            neighbor_dist=self.orca.neighbor_dist,
            max_neighbors=self.orca.max_neighbors,
            time_horizon=self.orca.time_horizon,
            dt=self.dt,
            safety_space=self.orca.radius_pad + self.safety_space,
            active=active,
        )
        return new[:, 0]


@dataclass(frozen=True, slots=True)
class SocialForcePolicy:
    """The cautious social-force policy of §IV.E (see ``crowdlens.sim.social_force``)."""

    dt: float
    params: SocialForceParams = field(default_factory=SocialForceParams)
    name: str = "force"

    def __call__(self, obs: JointObservation) -> NDArray[np.float64]:
        return social_force_velocities(obs, self.params, self.dt)


def make_policy(name: str, cfg: SimConfig, *, safety_space: float = 0.0, social_force: SocialForceParams | None = None) -> RobotPolicy:
    """A rule-based robot policy by name.

    Args:
        name: ``orca`` (the ORCA expert) or ``force`` (the social-force policy).
        cfg: the simulator (its step and the humans' ORCA parameters).
        safety_space: the ORCA expert's extra clearance (m).
        social_force: the force policy's gains (None: ``SocialForceParams()``).
    """
    if name == "orca":
        return OrcaExpert(dt=cfg.dt, orca=cfg.orca, safety_space=safety_space)
    if name == "force":
        return SocialForcePolicy(dt=cfg.dt, params=social_force if social_force is not None else SocialForceParams())
    raise ValueError(f"unknown policy {name!r}")
