"""Scenario generation (paper §V.A): initial positions, goals and attributes of one episode.

Agent 0 is the robot, agents 1..N the humans. Each episode draws from its own Generator
(``crowdlens.seeding.episode_rng``), so episode i is reproducible alone.

Choices the paper leaves open (documented in the README as well):

* ``circle``: every agent starts at a uniform random angle on the circle of radius R and heads
  for the diametrically opposite point; start and goal get independent U[−p, p] noise on x, y.
* ``street``: starts on the line y = −D/2 and goals on y = +D/2 (D = 8 m), x uniform in
  [−w, w]; each human crosses in either direction with probability 0.5 (the robot always goes
  from y = −D/2 to y = +D/2). Noise as above.
* ``static``: the robot as in ``circle``; humans start on the inner circle (2 m) and head for
  the opposite point unless static (probability 0.5), in which case the goal is the start and
  the human never moves.
* Rejection: a new agent whose start or goal is closer than r_i + r_j + margin to any placed
  agent's start or goal is redrawn (at most ``MAX_ATTEMPTS`` candidates per agent). The robot
  is placed first and never redrawn. Sequential placement can jam in a crowded layout (street
  with 10+ humans: the agents placed first leave no gap for the next one); then the episode's
  humans are placed again from scratch, from further draws of the same Generator, up to
  ``RESTARTS`` times, so the episode is still a function of its seed alone. Only a layout that
  jams every time is an error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SimConfig
from crowdlens.errors import CrowdlensError

MAX_ATTEMPTS = 10_000
BLOCK = 16
RESTARTS = 200
"""Fresh placements of a jammed episode's humans before the layout is declared too crowded."""
RESTART_ATTEMPTS = 256
"""Candidates per agent within one restart (a jam is cheaper to restart than to wait out)."""


class _Jammed(Exception):
    """No candidate of the budget fits: the agents placed so far leave no room."""


@dataclass(frozen=True, slots=True)
class EpisodeInit:
    """Initial conditions of one episode with A = 1 + N agents (agent 0 = robot).

    Attributes:
        starts: (A, 2) start positions (m, world frame).
        goals: (A, 2) goal positions (m).
        radii: (A,) radii (m).
        v_pref: (A,) preferred speeds (m/s).
        static: (A,) True for humans that never move (robot: False).
    """

    starts: NDArray[np.float64]
    goals: NDArray[np.float64]
    radii: NDArray[np.float64]
    v_pref: NDArray[np.float64]
    static: NDArray[np.bool_]


N_UNIFORMS = 7
"""Uniforms per candidate: angle (or start x), goal x, direction, 4 × position noise."""


def _candidates(
    cfg: SimConfig, agent: int, static: NDArray[np.bool_], uniforms: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Candidate (start, goal) pairs of one agent from raw uniforms.

    Args:
        cfg: the scenario.
        agent: 0 for the robot, 1..N for humans.
        static: (E,) whether the agent is a static human in each episode.
        uniforms: (E, K, 7) U[0, 1) draws, K candidates per episode.

    Returns:
        starts and goals, (E, K, 2) each (m, world frame).
    """
    noise = cfg.perturbation * (2.0 * uniforms[..., 3:7] - 1.0)
    if cfg.scenario == "street":
        half = cfg.street_distance / 2.0
        xs = cfg.street_half_width * (2.0 * uniforms[..., 0:2] - 1.0)
        upward = uniforms[..., 2] < 0.5 if agent > 0 else np.ones(uniforms.shape[:-1], dtype=bool)
        y0 = np.where(upward, -half, half)
        starts = np.stack([xs[..., 0], y0], axis=-1)
        goals = np.stack([xs[..., 1], -y0], axis=-1)
    else:
        radius = cfg.inner_circle_radius if (cfg.scenario == "static" and agent > 0) else cfg.circle_radius
        angle = 2.0 * np.pi * uniforms[..., 0]
        starts = radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        goals = -starts
    starts = starts + noise[..., 0:2]
    goals = np.where(static[:, None, None], starts, goals + noise[..., 2:4])
    return starts, goals


def sample_episodes(cfg: SimConfig, rngs: Sequence[np.random.Generator]) -> list[EpisodeInit]:
    """Draw the initial conditions of E episodes of ``cfg`` (one Generator per episode).

    Each episode's draws come only from its own Generator and in a fixed order (attributes,
    then a block of ``BLOCK`` candidates per agent, then — rarely — further blocks for agents
    whose first block was all rejected), so an episode is the same alone or in any batch.
    The rejection tests are vectorized over the episodes of the batch.
    """
    n_eps, n_agents = len(rngs), 1 + cfg.n_humans
    attrs = np.stack([rng.random((2, n_agents)) for rng in rngs])  # (E, 2, A)
    blocks = np.stack([rng.random((n_agents, BLOCK, N_UNIFORMS)) for rng in rngs])  # (E, A, K, 7)
    radii = np.full((n_eps, n_agents), cfg.human_radius)
    radii[:, 0] = cfg.robot_radius
    v_pref = cfg.human_v_pref + cfg.human_v_pref_noise * (2.0 * attrs[:, 0] - 1.0)
    v_pref[:, 0] = cfg.robot_v_pref + cfg.robot_v_pref_noise * (2.0 * attrs[:, 0, 0] - 1.0)
    static = np.zeros((n_eps, n_agents), dtype=bool)
    if cfg.scenario == "static":
        static[:, 1:] = attrs[:, 1, 1:] < cfg.static_probability
    starts = np.zeros((n_eps, n_agents, 2))
    goals = np.zeros((n_eps, n_agents, 2))
    jammed: set[int] = set()
    if cfg.robot_start == "fixed":
        starts[:, 0] = (0.0, -cfg.circle_radius)
        goals[:, 0] = (0.0, cfg.circle_radius)
    else:
        robot_starts, robot_goals = _candidates(cfg, 0, static[:, 0], blocks[:, 0, :1])
        starts[:, 0], goals[:, 0] = robot_starts[:, 0], robot_goals[:, 0]
    for agent in range(1, n_agents):
        placed = np.concatenate([starts[:, :agent], goals[:, :agent]], axis=1)  # (E, 2·agent, 2)
        min_gap = np.concatenate([radii[:, :agent], radii[:, :agent]], axis=1) + radii[:, agent : agent + 1] + cfg.spawn_margin
        cand_starts, cand_goals = _candidates(cfg, agent, static[:, agent], blocks[:, agent])
        valid = _valid(cand_starts, cand_goals, placed, min_gap)  # (E, K)
        first = np.argmax(valid, axis=1)
        rows = np.arange(n_eps)
        starts[:, agent], goals[:, agent] = cand_starts[rows, first], cand_goals[rows, first]
        for e in np.flatnonzero(~valid.any(axis=1)):
            if e in jammed:
                continue
            try:
                starts[e, agent], goals[e, agent] = _redraw(cfg, agent, static[e, agent], rngs[int(e)], placed[e], min_gap[e], MAX_ATTEMPTS)
            except _Jammed:
                jammed.add(int(e))
    for index in sorted(jammed):  # only episodes that would otherwise fail: every other episode is unchanged
        starts[index, 1:], goals[index, 1:] = _restart(cfg, rngs[index], static[index], radii[index], starts[index, 0], goals[index, 0])
    return [EpisodeInit(starts=starts[e], goals=goals[e], radii=radii[e], v_pref=v_pref[e], static=static[e]) for e in range(n_eps)]


def _valid(
    starts: NDArray[np.float64], goals: NDArray[np.float64], placed: NDArray[np.float64], min_gap: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """(E, K) candidates whose start and goal both keep ``min_gap`` (E, P) from every placed point (E, P, 2)."""
    gap_start = np.linalg.norm(starts[:, :, None] - placed[:, None], axis=-1)  # (E, K, P)
    gap_goal = np.linalg.norm(goals[:, :, None] - placed[:, None], axis=-1)
    valid: NDArray[np.bool_] = np.all((gap_start >= min_gap[:, None]) & (gap_goal >= min_gap[:, None]), axis=-1)
    return valid


def _redraw(
    cfg: SimConfig,
    agent: int,
    static: bool,
    rng: np.random.Generator,
    placed: NDArray[np.float64],
    min_gap: NDArray[np.float64],
    attempts: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Further candidate blocks for one agent of one episode until one fits.

    Raises:
        _Jammed: none of ``attempts`` candidates fits.
    """
    for _ in range(max(attempts // BLOCK, 1)):
        uniforms = rng.random((1, BLOCK, N_UNIFORMS))
        starts, goals = _candidates(cfg, agent, np.array([static]), uniforms)
        valid = _valid(starts, goals, placed[None], min_gap[None])[0]
        if valid.any():
            first = int(np.argmax(valid))
            return starts[0, first], goals[0, first]
    raise _Jammed


def _restart(
    cfg: SimConfig,
    rng: np.random.Generator,
    static: NDArray[np.bool_],
    radii: NDArray[np.float64],
    robot_start: NDArray[np.float64],
    robot_goal: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Place every human of one jammed episode again, from scratch (the robot stays).

    Returns:
        (N, 2) starts and goals of the humans.

    Raises:
        CrowdlensError: every one of ``RESTARTS`` placements jammed: the layout is too crowded.
    """
    n_agents = 1 + cfg.n_humans
    for _ in range(RESTARTS):
        starts, goals = np.zeros((n_agents, 2)), np.zeros((n_agents, 2))
        starts[0], goals[0] = robot_start, robot_goal
        try:
            for agent in range(1, n_agents):
                placed = np.concatenate([starts[:agent], goals[:agent]])
                min_gap = np.concatenate([radii[:agent], radii[:agent]]) + radii[agent] + cfg.spawn_margin
                starts[agent], goals[agent] = _redraw(cfg, agent, bool(static[agent]), rng, placed, min_gap, RESTART_ATTEMPTS)
        except _Jammed:
            continue
        return starts[1:], goals[1:]
    raise CrowdlensError(
        f"could not place {cfg.n_humans} humans in scenario {cfg.scenario!r} without overlap in {RESTARTS} tries; "
        "use fewer humans, a smaller spawn_margin or a larger scenario"
    )


def sample_episode(cfg: SimConfig, rng: np.random.Generator) -> EpisodeInit:
    """The initial conditions of one episode (same as its row in ``sample_episodes``)."""
    return sample_episodes(cfg, [rng])[0]


LAYOUT_PROBES = 16
"""Episodes :func:`check_layout` places to tell a feasible crowd from one that jams."""


def check_layout(cfg: SimConfig) -> None:
    """Refuse, before any episode, a crowd too dense for the scenario to place.

    Places the humans of ``LAYOUT_PROBES`` episodes (seeds of a stream of their own, never an
    episode's); a layout that jams in every restart of any of them is refused here, so that a
    Gymnasium env fails at construction rather than at some later seed. Measured: street
    with 11 humans places all of 300 episode seeds; with 12 most of them jam.

    Raises:
        CrowdlensError: the crowd does not fit.
    """
    rngs = [np.random.default_rng([0x1A70, index]) for index in range(LAYOUT_PROBES)]
    sample_episodes(cfg, rngs)
