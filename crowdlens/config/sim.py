"""The simulator's configuration: scenario, agents, step rules, rewards, the humans' ORCA and presets.

Units are SI (metres, seconds, m/s) unless a field says otherwise. ``SimConfig()`` is the
paper's environment — the one every command evaluates by default — and presets change it.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Any, Literal, TypeGuard

from crowdlens.config.core import override, to_dict
from crowdlens.errors import CrowdlensError

Scenario = Literal["circle", "street", "static"]
SCENARIOS: tuple[Scenario, ...] = typing.get_args(Scenario)


def is_scenario(name: str) -> TypeGuard[Scenario]:
    """Whether ``name`` is one of :data:`SCENARIOS`."""
    return name in SCENARIOS


@dataclass(frozen=True, kw_only=True, slots=True)
class OrcaParams:
    """Parameters of the humans' ORCA (RVO2 semantics, CrowdNav's hard-coded values)."""

    neighbor_dist: float = 10.0
    """Agents farther than this (m, centre to centre) are ignored."""
    max_neighbors: int = 10
    """Each agent keeps at most this many closest neighbours."""
    time_horizon: float = 5.0
    """Look-ahead of the velocity obstacles (s)."""
    radius_pad: float = 0.01
    """Added to every radius an agent sees (m); CrowdNav's ORCA adds 0.01 m."""

    def __post_init__(self) -> None:
        if self.neighbor_dist <= 0 or self.time_horizon <= 0:
            raise ValueError("neighbor_dist and time_horizon must be positive")
        if self.max_neighbors < 1:
            raise ValueError("max_neighbors must be at least 1")


@dataclass(frozen=True, kw_only=True, slots=True)
class SocialForceParams:
    """Cautious social-force robot policy (paper §IV.E: low attraction, high repulsion).

    v_new = v + dt·(F_goal + Σ_j F_j), clipped to v_des = ``speed_fraction``·v_pref, with
    F_goal = goal_gain·(v_des·e_goal − v) and F_j = repulsion_strength·exp((r_i + r_j − d_ij)/repulsion_range)·n_ij.
    The paper gives no values. Starting from CrowdNav++'s form (K = 1, A = 2, B = 1, full speed),
    the gains are 3× the repulsion with a short range and 60 % of v_pref — the attraction toward
    the goal is a slow desired speed, so the force field, not the goal, dominates near people —
    and a 4 s constant-velocity look-ahead over the robot's 81 actions vetoes the force's velocity
    when it would touch a human. All were chosen on calibration seeds (1000 episodes of circle
    crossing from seed 200000; ``reports/calibration/``): SR 0.988 at 4 humans, CR 0.1 / 0.8 / 0.9 %
    at 4 / 6 / 8 humans, RT 16.6 / 18.1 / 19.5 s (without the look-ahead: CR 1.8 / 3.8 / 7.8 % on
    the test seeds).
    """

    goal_gain: float = 2.0
    """Relaxation gain K = 1/τ toward the desired velocity (1/s); CrowdNav++ uses 1."""
    repulsion_strength: float = 6.0
    """Repulsion amplitude A (m/s²); CrowdNav++ uses 2."""
    repulsion_range: float = 0.3
    """Repulsion length scale B (m); CrowdNav++ uses 1 (which here stalls the robot near humans standing at their goals)."""
    speed_fraction: float = 0.6
    """Desired and maximum speed as a fraction of the robot's v_pref (cautious: < 1)."""
    stop_distance: float = 0.05
    """Within this surface distance (m) of a human, the velocity component toward that human is removed."""
    cutoff: float = 3.0
    """Humans farther than this (m, surface to surface) exert no force."""
    lookahead: float = 4.0
    """Look-ahead (s) of the collision filter; 0 turns it off. When on, the force's velocity is
    replaced by the nearest candidate (the 81 actions at up to the desired speed, and the force's
    own velocity) that touches no human within ``lookahead`` seconds if the robot and every
    human kept their velocities; if none qualifies, the candidate whose first contact is latest."""
    clearance: float = 0.0
    """Extra margin (m) added to the radii in the look-ahead's contact test."""

    def __post_init__(self) -> None:
        if self.lookahead < 0 or self.clearance < 0:
            raise ValueError("lookahead and clearance must be non-negative")
        if self.repulsion_range <= 0 or not 0.0 < self.speed_fraction <= 1.0:
            raise ValueError("repulsion_range must be positive and speed_fraction in (0, 1]")
        if self.goal_gain < 0 or self.repulsion_strength < 0 or self.stop_distance < 0 or self.cutoff < 0:
            raise ValueError("goal_gain, repulsion_strength, stop_distance and cutoff must be non-negative")


@dataclass(frozen=True, kw_only=True, slots=True)
class SimConfig:
    """The crowd simulator: scenario, agents, step rules and rewards (paper §III, §V.A; CrowdNav).

    The defaults are the paper's setting, demonstrations and test episodes alike: visible robot,
    human actions quantized to the 81 velocities (§V.B). Choices the paper leaves open are
    documented on each field and in the README.
    """

    scenario: Scenario = "circle"
    """``circle`` (circle crossing), ``street`` (street crossing) or ``static`` (circle with static humans)."""
    n_humans: int = 4
    dt: float = 0.25
    """Simulation step (s)."""
    time_limit: float = 25.0
    """An episode still running when sim time reaches this (s) is truncated (timeout): at most 100 steps."""
    circle_radius: float = 4.0
    """Radius of the robot's (and, in ``circle``, the humans') start/goal circle (m)."""
    inner_circle_radius: float = 2.0
    """``static`` scenario: radius of the humans' circle (m)."""
    static_probability: float = 0.5
    """``static`` scenario: probability that a human never moves."""
    street_distance: float = 8.0
    """``street`` scenario: distance between the start and goal lines (m)."""
    street_half_width: float = 4.0
    """``street`` scenario: start/goal x is drawn in [−w, w] (m). Not given by the paper."""
    perturbation: float = 0.5
    """Uniform ±noise (m) added independently to the x and y of every start and goal."""
    spawn_margin: float = 0.2
    """A spawn closer than r_i + r_j + margin to a placed start or goal is redrawn (m)."""
    human_radius: float = 0.3
    robot_radius: float = 0.3
    human_v_pref: float = 1.0
    """Mean preferred speed of humans (m/s)."""
    human_v_pref_noise: float = 0.5
    """Humans' v_pref = human_v_pref + U[−noise, noise] (m/s)."""
    robot_v_pref: float = 1.0
    robot_v_pref_noise: float = 0.0
    """Robot's v_pref = robot_v_pref + U[−noise, noise] (m/s); the paper fixes 1.0."""
    robot_start: Literal["random", "fixed"] = "random"
    """``random``: the robot is placed like the scenario's agents; ``fixed``: (0, −R) → (0, R), CrowdNav's rule."""
    robot_visible: bool = True
    """Humans see (and avoid) the robot. The paper: visible; CrowdNav's own results: invisible."""
    human_action_quantization: bool = True
    """Humans execute the nearest of the 81 discrete velocities (paper §V.B: "to add suboptimality")."""
    orca: OrcaParams = field(default_factory=OrcaParams)
    success_reward: float = 1.0
    collision_penalty: float = -0.25
    discomfort_dist: float = 0.2
    """Surface distance (m) under which the discomfort penalty applies."""
    discomfort_penalty_factor: float = 0.5
    """Discomfort reward = factor·(d_min − discomfort_dist)·dt (eq. 3)."""

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose one of {', '.join(SCENARIOS)}")
        if self.n_humans < 1:
            raise ValueError("n_humans must be at least 1")
        if self.dt <= 0 or self.time_limit <= 0:
            raise ValueError("dt and time_limit must be positive")
        if self.robot_start not in ("random", "fixed"):
            raise ValueError("robot_start must be 'random' or 'fixed'")
        if not 0.0 <= self.static_probability <= 1.0:
            raise ValueError("static_probability must be in [0, 1]")

    @property
    def max_steps(self) -> int:
        """Number of steps after which an episode times out."""
        return int(round(self.time_limit / self.dt))


Preset = Literal["paper", "crowdnav"]
DEFAULT_PRESET: Preset = "paper"
"""The preset of every command without ``--preset``: ``SimConfig()`` as it is."""
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # CrowdNav's env.config: robot fixed at (0, -4) -> (0, 4), invisible, 5 humans, no speed noise,
    # humans driven by unquantized ORCA.
    "crowdnav": {
        "robot_start": "fixed",
        "robot_visible": False,
        "n_humans": 5,
        "human_v_pref_noise": 0.0,
        "human_action_quantization": False,
    },
}
"""Named changes to ``SimConfig()``: ``paper`` (the defaults) and ``crowdnav`` (CrowdNav's own setting)."""


def sim_config(preset: str = DEFAULT_PRESET, **overrides: Any) -> SimConfig:
    """The preset's SimConfig with ``overrides`` applied (None values are ignored).

    Raises:
        CrowdlensError: an unknown preset or field, or a value the config refuses.
    """
    if preset not in PRESETS:
        raise CrowdlensError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return override(override(SimConfig(), PRESETS[preset]), overrides)


def sim_differences(recorded: typing.Mapping[str, Any], sim: SimConfig) -> dict[str, tuple[Any, Any]]:
    """Where a recorded simulator config (``to_dict`` form: a dataset's, a checkpoint's) differs from ``sim``.

    Returns:
        field name (``orca.time_horizon`` for a nested one) → (recorded value, ``sim``'s value),
        in ``SimConfig``'s field order. A field only one side has (a file of another crowdlens
        version) is not compared.
    """
    differences: dict[str, tuple[Any, Any]] = {}

    def compare(old: typing.Mapping[str, Any], new: typing.Mapping[str, Any], prefix: str) -> None:
        for name, value in new.items():
            if name not in old:
                continue
            if isinstance(value, dict) and isinstance(old[name], typing.Mapping):
                compare(old[name], value, f"{prefix}{name}.")
            elif old[name] != value:
                differences[prefix + name] = (old[name], value)

    compare(recorded, to_dict(sim), "")
    return differences
