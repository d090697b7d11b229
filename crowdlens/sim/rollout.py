"""Run many episodes as one batch and keep each episode's full record."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import SimConfig
from crowdlens.sim.actions import quantize_to_action_velocities
from crowdlens.sim.dynamics import Event
from crowdlens.sim.env import CrowdEnv
from crowdlens.sim.observe import JointObservation, position, v_pref
from crowdlens.sim.policies import RobotPolicy

OUTCOMES: tuple[str, ...] = ("success", "collision", "timeout")


@dataclass(frozen=True, slots=True)
class EpisodeRecord:
    """One finished episode with T steps (world frame, SI units).

    Attributes:
        episode_seed: the seed that regenerates the episode alone.
        scenario: scenario name.
        robot: (T + 1, 9) robot full state at every step, the final one included.
        humans: (T + 1, N, 5) humans' observable states.
        human_goals: (N, 2) hidden goals (m).
        human_v_pref: (N,) hidden preferred speeds (m/s).
        human_static: (N,) humans that never move.
        actions: (T,) executed action index, −1 for a continuous command.
        velocities: (T, 2) executed robot velocity (m/s).
        rewards: (T,) eq. 3.
        events: (T,) ``Event`` codes.
        d_min: (T,) closest robot–human surface distance during each step (m).
        dt: step (s).
    """

    episode_seed: int
    scenario: str
    robot: NDArray[np.float64]
    humans: NDArray[np.float64]
    human_goals: NDArray[np.float64]
    human_v_pref: NDArray[np.float64]
    human_static: NDArray[np.bool_]
    actions: NDArray[np.int64]
    velocities: NDArray[np.float64]
    rewards: NDArray[np.float64]
    events: NDArray[np.int8]
    d_min: NDArray[np.float64]
    dt: float

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_humans(self) -> int:
        return int(self.humans.shape[1])

    @property
    def outcome(self) -> str:
        last = int(self.events[-1])
        return {Event.GOAL: "success", Event.COLLISION: "collision", Event.TIMEOUT: "timeout"}[Event(last)]

    @property
    def nav_time(self) -> float:
        """Time until the episode ended (s)."""
        return self.length * self.dt

    @property
    def path_length(self) -> float:
        """Distance travelled by the robot (m)."""
        return float(np.linalg.norm(np.diff(position(self.robot), axis=0), axis=1).sum())

    @property
    def min_separation(self) -> float:
        """Closest robot–human surface distance over the episode (m)."""
        return float(self.d_min.min())

    @property
    def discomfort_steps(self) -> int:
        """Steps with d_min under the discomfort distance (0.2 m), collisions excluded."""
        return int(np.count_nonzero((self.d_min < 0.2) & (self.d_min >= 0.0)))


@dataclass(frozen=True, slots=True)
class Command:
    """What a controller tells the robot at one step, for B episodes.

    Attributes:
        velocity: (B, 2) commanded velocity (m/s, world frame).
        action: (B,) executed action index, −1 for a continuous command.
        trace: extra per-episode values to keep for every step (name → (B, ...) array),
            e.g. a detector's score; returned by ``run_batch_traced``.
    """

    velocity: NDArray[np.float64]
    action: NDArray[np.int64]
    trace: dict[str, NDArray[Any]] = field(default_factory=dict)


Controller = Callable[[JointObservation], Command]


def policy_controller(policy: RobotPolicy, *, quantize: bool) -> Controller:
    """Wrap a velocity policy; with ``quantize`` it executes the nearest of the 81 actions."""

    def control(obs: JointObservation) -> Command:
        velocity = policy(obs)
        if quantize:
            actions, velocity = quantize_to_action_velocities(velocity, v_pref(obs.robot))
            return Command(velocity, actions)
        return Command(velocity, np.full(obs.batch_size, -1, dtype=np.int64))

    return control


def _placeholder(like: NDArray[Any], batch: int) -> NDArray[Any]:
    """(batch, …) of ``like``'s dtype filled with a placeholder: NaN, −1, or False / 0 (never read)."""
    kind = like.dtype.kind
    fill: Any = np.nan if kind in "fc" else -1 if kind == "i" else 0
    return np.full((batch, *like.shape[1:]), fill, dtype=like.dtype)


def _scatter(command: Command, rows: NDArray[np.bool_]) -> Command:
    """A command of the running ``rows`` spread onto the whole batch; ended episodes get placeholders
    (the environment ignores their velocities, and their traces are cut away)."""
    batch = rows.shape[0]
    velocity = np.zeros((batch, *command.velocity.shape[1:]), dtype=command.velocity.dtype)
    velocity[rows] = command.velocity
    action = np.full(batch, -1, dtype=command.action.dtype)
    action[rows] = command.action
    trace = {}
    for name, values in command.trace.items():
        full = _placeholder(values, batch)
        full[rows] = values
        trace[name] = full
    return Command(velocity, action, trace)


def run_batch_traced(
    cfg: SimConfig,
    controller: Controller,
    episode_seeds: Sequence[int] | NDArray[np.integer],
    *,
    on_episode_end: Callable[[int], None] | None = None,
) -> list[tuple[EpisodeRecord, dict[str, NDArray[Any]]]]:
    """Run the episodes of ``episode_seeds`` together until all have ended.

    Returns, per episode, its record and the controller's traces cut to the episode's T steps.
    """
    env = CrowdEnv(cfg)
    obs = env.reset(episode_seeds)
    state = env.state
    batch = state.batch_size
    robots, humans = [obs.robot], [obs.humans]
    actions, velocities, rewards, events, d_mins = [], [], [], [], []
    traces: dict[str, list[NDArray[Any]]] = {}
    lengths = np.zeros(batch, dtype=np.int64)
    while not env.done.all():
        running = ~env.done
        # The controller decides for the running episodes only: by the last steps most have ended,
        # and a network's rows, like the force policy's, do not depend on the other rows.
        command = controller(obs) if running.all() else _scatter(controller(obs.rows(running)), running)
        obs, result = env.step(command.velocity)
        lengths += running
        robots.append(obs.robot)
        humans.append(obs.humans)
        actions.append(command.action)
        velocities.append(result.robot_velocity)
        rewards.append(result.reward)
        events.append(result.event)
        d_mins.append(result.d_min)
        for name, values in command.trace.items():
            traces.setdefault(name, []).append(values)
        if on_episode_end is not None:
            ended = int(np.count_nonzero(running & env.done))
            if ended:
                on_episode_end(ended)
    robot_t, humans_t = np.stack(robots, axis=1), np.stack(humans, axis=1)  # (B, T+1, ...)
    action_t, velocity_t = np.stack(actions, axis=1), np.stack(velocities, axis=1)
    reward_t, event_t, dmin_t = np.stack(rewards, axis=1), np.stack(events, axis=1), np.stack(d_mins, axis=1)
    trace_t = {name: np.stack(values, axis=1) for name, values in traces.items()}  # (B, T, ...)
    out = []
    for b in range(batch):
        t = int(lengths[b])
        n = int(state.active[b, 1:].sum())
        record = EpisodeRecord(
            episode_seed=int(env.episode_seeds[b]),
            scenario=cfg.scenario,
            robot=robot_t[b, : t + 1],
            humans=humans_t[b, : t + 1, :n],
            human_goals=state.goals[b, 1 : 1 + n],
            human_v_pref=state.v_pref[b, 1 : 1 + n],
            human_static=state.static[b, 1 : 1 + n],
            actions=action_t[b, :t],
            velocities=velocity_t[b, :t],
            rewards=reward_t[b, :t],
            events=event_t[b, :t],
            d_min=dmin_t[b, :t],
            dt=cfg.dt,
        )
        out.append((record, {name: values[b, :t] for name, values in trace_t.items()}))
    return out


def run_batch(
    cfg: SimConfig,
    controller: Controller,
    episode_seeds: Sequence[int] | NDArray[np.integer],
    *,
    on_episode_end: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    """Run the episodes of ``episode_seeds`` together until all have ended."""
    return [record for record, _ in run_batch_traced(cfg, controller, episode_seeds, on_episode_end=on_episode_end)]


def run_episodes(
    cfg: SimConfig,
    controller: Controller,
    episode_seeds: Sequence[int] | NDArray[np.integer],
    *,
    batch_size: int = 1024,
    on_episode_end: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    """Run episodes in batches of ``batch_size``; the result follows ``episode_seeds``' order."""
    seeds = np.asarray(episode_seeds, dtype=np.int64)
    records: list[EpisodeRecord] = []
    for start in range(0, len(seeds), batch_size):
        records.extend(run_batch(cfg, controller, seeds[start : start + batch_size], on_episode_end=on_episode_end))
    return records
