"""The data side of training: TransitionArrays → torch tensors, batches, splits and seed streams.

States become CrowdNav's ego-centric rows (``crowdlens.sim.observe.ego_rows``) once, for the
whole dataset. Every random choice of a training run derives from its seed by name (init,
batch at step t, split), so a run interrupted and resumed at step t draws the same batches as
an uninterrupted one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from crowdlens.data.loader import EPISODE_FILE_STRIDE
from crowdlens.data.transitions import TransitionArrays
from crowdlens.provenance import CrowdlensError
from crowdlens.seeding import named_rng
from crowdlens.sim.actions import N_ACTIONS, action_velocities, goal_frame_actions, quantize_velocities
from crowdlens.sim.observe import EGO_DIM, SELF_DIM, ego_rows, goal_heading

HUMAN_DIM = EGO_DIM - SELF_DIM
"""Human features per ego row (7)."""

# Named random streams of a training run (``crowdlens.seeding.named_rng``).
STREAM_INIT = "torch_init"
STREAM_BATCH = "batch"
STREAM_SPLIT = "heldout_split"
STREAM_SYNTHETIC = "synthetic_data"


@dataclass(frozen=True, slots=True)
class TransitionTensors:
    """A dataset as torch tensors, in the robot-centric (ego) frame.

    Attributes:
        obs: (M, N, 13) float32 ego rows of s_t.
        mask: (M, N) bool, True for real humans at t.
        next_obs: (M, N, 13) float32 ego rows of s_{t+1}.
        next_mask: (M, N) bool.
        action: (M,) int64 goal-frame action index (the dataset's world-frame action, re-expressed
            in the robot→goal frame the ego rows use; see ``crowdlens.sim.actions``).
        reward: (M,) float32.
        terminal: (M,) bool, collision or goal (no bootstrap); timeouts are not terminal.
        discount: (M,) float32 per-step discount γ^(dt·v_pref).
        episode: (M,) int64 episode id.
    """

    obs: Tensor
    mask: Tensor
    next_obs: Tensor
    next_mask: Tensor
    action: Tensor
    reward: Tensor
    terminal: Tensor
    discount: Tensor
    episode: Tensor

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def take(self, index: Tensor) -> TransitionTensors:
        """Rows ``index`` (int64 (B,) or bool (M,))."""
        return TransitionTensors(
            obs=self.obs[index],
            mask=self.mask[index],
            next_obs=self.next_obs[index],
            next_mask=self.next_mask[index],
            action=self.action[index],
            reward=self.reward[index],
            terminal=self.terminal[index],
            discount=self.discount[index],
            episode=self.episode[index],
        )


def ego_tensor(robot: NDArray[np.floating], humans: NDArray[np.floating], mask: NDArray[np.bool_]) -> Tensor:
    """Ego rows (…, N, 13) float32 of world-frame states, padding rows zeroed (the networks' input)."""
    rows = ego_rows(robot.astype(np.float32), humans.astype(np.float32))
    # Padding rows are garbage after the transform; zero them so nothing non-finite survives.
    rows = np.where(mask[..., None], rows, 0.0).astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(rows))


def transition_tensors(transitions: TransitionArrays, gamma: float) -> TransitionTensors:
    """Ego rows, masks and per-step discounts of every transition.

    Args:
        transitions: world-frame transitions (see ``TransitionArrays``).
        gamma: discount per second at v_pref; the step discount is gamma^(dt·v_pref) with v_pref
            the robot's preferred speed (robot[:, 7]) [paper eq. 1].

    Returns:
        The tensors; states are float32.

    Raises:
        CrowdlensError: the dataset is empty, has no human slot, holds an action outside
            [0, 81) or a non-finite state.
    """
    m = len(transitions)
    if m == 0:
        raise CrowdlensError("the dataset holds no transitions")
    if transitions.humans.ndim != 3 or transitions.humans.shape[1] == 0:
        raise CrowdlensError("the dataset has no human slots; the encoders need at least one row per state")
    world_action = np.asarray(transitions.action, dtype=np.int64)
    if world_action.min() < 0 or world_action.max() >= N_ACTIONS:
        raise CrowdlensError(f"the dataset holds action indices outside [0, {N_ACTIONS})")
    # Datasets record world-frame actions; the networks see the goal frame (sim.actions).
    v_pref_f = transitions.robot[:, 7].astype(np.float64)
    heading = goal_heading(transitions.robot)
    action = goal_frame_actions(action_velocities(world_action, v_pref_f), v_pref_f, heading)
    for name, robot, humans, mask in (
        ("state", transitions.robot, transitions.humans, transitions.human_mask),
        ("next state", transitions.next_robot, transitions.next_humans, transitions.next_human_mask),
    ):
        if not (np.isfinite(robot).all() and np.isfinite(humans[mask]).all()):
            raise CrowdlensError(f"the dataset holds a non-finite {name}")
    v_pref = transitions.robot[:, 7].astype(np.float64)
    discount = np.power(gamma, transitions.dt * v_pref).astype(np.float32)

    return TransitionTensors(
        obs=ego_tensor(transitions.robot, transitions.humans, transitions.human_mask),
        mask=torch.from_numpy(np.ascontiguousarray(transitions.human_mask, dtype=np.bool_)),
        next_obs=ego_tensor(transitions.next_robot, transitions.next_humans, transitions.next_human_mask),
        next_mask=torch.from_numpy(np.ascontiguousarray(transitions.next_human_mask, dtype=np.bool_)),
        action=torch.from_numpy(action.copy()),
        reward=torch.from_numpy(np.asarray(transitions.reward, dtype=np.float32).copy()),
        terminal=torch.from_numpy(np.asarray(transitions.terminal, dtype=np.bool_).copy()),
        discount=torch.from_numpy(discount),
        episode=torch.from_numpy(np.asarray(transitions.episode, dtype=np.int64).copy()),
    )


# --------------------------------------------------------------------------- seeds and batches


def stream_seed(seed: int, stream: str, *index: int) -> int:
    """A 63-bit integer seed of the named stream ``stream`` (and optional indices) of root ``seed``."""
    return int(named_rng(seed, stream, *index).integers(0, 2**63 - 1))


@contextlib.contextmanager
def torch_init_scope(seed: int, stream: str = STREAM_INIT) -> Iterator[None]:
    """Seed torch's global generator for module construction, then restore it.

    nn.Module initialisers draw from the global generator; forking it keeps construction
    deterministic without leaking a seed into the caller's global state.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(stream_seed(seed, stream))
        yield


def batch_indices(seed: int, step: int, n: int, batch_size: int) -> Tensor:
    """Uniform-with-replacement row indices (batch_size,) int64 of gradient step ``step``.

    Drawn from a generator keyed by (seed, step), so resuming at any step repeats the batches.
    """
    rng = named_rng(seed, STREAM_BATCH, step)
    return torch.from_numpy(rng.integers(0, n, size=batch_size, dtype=np.int64))


def episode_split(episode: NDArray[np.integer] | Tensor, fraction: float, seed: int) -> tuple[Tensor, Tensor]:
    """Split rows by episode: (train_mask, heldout_mask), each (M,) bool.

    round(fraction · n_episodes) episodes (at least 1, at most n_episodes − 1) are held out.

    Raises:
        CrowdlensError: fewer than two episodes.
    """
    episode_np = episode.numpy() if isinstance(episode, Tensor) else np.asarray(episode)
    unique = np.unique(episode_np)
    if unique.size < 2:
        raise CrowdlensError("the dataset needs at least two episodes for a held-out split")
    n_held = int(np.clip(round(fraction * unique.size), 1, unique.size - 1))
    rng = named_rng(seed, STREAM_SPLIT)
    held = rng.choice(unique, size=n_held, replace=False)
    heldout = torch.from_numpy(np.isin(episode_np, held))
    return ~heldout, heldout


def episode_ranges(episode: NDArray[np.integer] | Tensor) -> list[list[int]]:
    """The dataset's episode seeds as sorted, merged half-open ranges [[start, stop), …].

    Checkpoints record them so an evaluation can refuse test seeds the model was trained on.
    """
    values = episode.numpy() if isinstance(episode, Tensor) else np.asarray(episode)
    # A multi-file load offsets file i's ids by i·EPISODE_FILE_STRIDE; the seed is the remainder.
    unique = np.unique(values.astype(np.int64) % EPISODE_FILE_STRIDE)
    ranges: list[list[int]] = []
    for value in unique.tolist():
        if ranges and ranges[-1][1] == value:
            ranges[-1][1] = value + 1
        else:
            ranges.append([value, value + 1])
    return ranges


def in_chunks(fn: Callable[[Tensor], Tensor], index: Tensor, chunk_size: int) -> Tensor:
    """Concatenate ``fn(index[k:k + chunk_size])`` over chunks, under ``torch.no_grad``."""
    outputs: list[Tensor] = []
    with torch.no_grad():
        for start in range(0, int(index.shape[0]), chunk_size):
            outputs.append(fn(index[start : start + chunk_size]))
    return torch.cat(outputs, dim=0)


# --------------------------------------------------------------------------- synthetic data


def synthetic_transitions(
    n_episodes: int,
    *,
    n_humans: int = 4,
    seed: int = 0,
    dt: float = 0.25,
    max_steps: int = 100,
    radius: float = 4.0,
) -> TransitionArrays:
    """A circle-crossing-like dataset for tests and benchmarks (no simulator, no ORCA).

    The robot starts on a circle of ``radius`` and heads for the opposite point with the
    quantized goal direction plus noise (so the data covers a few actions per state); humans
    cross the circle at constant noisy velocity without reacting. Episodes end at the goal
    (reward 1, terminal), in a collision (−0.25, terminal) or after ``max_steps`` (timeout).
    The data is only shaped like CrowdNav's: use the simulator's rollouts for experiments.
    """
    rng = named_rng(seed, STREAM_SYNTHETIC)
    e = n_episodes
    angle = rng.uniform(0, 2 * np.pi, size=e)
    r_pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    r_goal = -r_pos
    h_angle = rng.uniform(0, 2 * np.pi, size=(e, n_humans))
    h_pos = np.stack([radius * np.cos(h_angle), radius * np.sin(h_angle)], -1) + rng.normal(0, 0.3, (e, n_humans, 2))
    h_speed = rng.uniform(0.5, 1.5, size=(e, n_humans, 1))
    h_target = radius * np.stack([np.cos(h_angle + np.pi), np.sin(h_angle + np.pi)], -1)
    h_target = h_target + rng.normal(0, 1.5, h_target.shape)
    h_dir = h_target - h_pos
    h_vel = h_dir / np.linalg.norm(h_dir, axis=-1, keepdims=True) * h_speed
    r_speed = rng.uniform(0.5, 1.0, size=(e, 1))
    r_vel = np.zeros((e, 2))
    alive = np.ones(e, dtype=bool)
    rows: dict[str, list[NDArray[np.generic]]] = {k: [] for k in ("robot", "humans", "action", "reward",
                                                                   "next_robot", "next_humans", "terminal",
                                                                   "timeout", "episode", "step")}  # fmt: skip

    def robot_state(
        pos: NDArray[np.float64], vel: NDArray[np.float64], goal: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        n = pos.shape[0]
        return np.concatenate([pos, vel, np.full((n, 1), 0.3), goal, np.ones((n, 1)), np.zeros((n, 1))], axis=-1)

    for t in range(max_steps):
        alive_idx = np.flatnonzero(alive)
        if alive_idx.size == 0:
            break
        pos, vel = r_pos[alive_idx], r_vel[alive_idx]
        to_goal = r_goal[alive_idx] - pos
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        hp, hv = h_pos[alive_idx], h_vel[alive_idx]
        desired = to_goal / np.maximum(dist, 1e-9) * np.minimum(r_speed[alive_idx], dist / dt)
        # A crude expert: repulsion from humans closer than 2 m, then action noise.
        away = pos[:, None, :] - hp  # (E, H, 2)
        d_h = np.linalg.norm(away, axis=-1, keepdims=True)
        desired = desired + (away / np.maximum(d_h, 1e-6) ** 2 * (d_h < 2.0)).sum(axis=1)
        desired = desired + rng.normal(0, 0.2, desired.shape)
        action = quantize_velocities(desired, 1.0)
        new_vel = action_velocities(action, 1.0)
        new_pos = pos + new_vel * dt
        new_hv = hv + rng.normal(0, 0.05, hv.shape)
        new_hp = hp + new_hv * dt
        reached = np.linalg.norm(r_goal[alive_idx] - new_pos, axis=-1) < 0.3
        collided = (np.linalg.norm(new_hp - new_pos[:, None, :], axis=-1) < 0.6).any(axis=-1) & ~reached
        timeout = ~(reached | collided) & (t == max_steps - 1)
        robot_now = robot_state(pos, vel, r_goal[alive_idx])
        humans_now = np.concatenate([hp, hv, np.full(hp.shape[:-1] + (1,), 0.3)], axis=-1)
        rows["robot"].append(robot_now)
        rows["humans"].append(humans_now)
        rows["action"].append(action)
        rows["reward"].append(np.where(reached, 1.0, np.where(collided, -0.25, 0.0)))
        rows["next_robot"].append(robot_state(new_pos, new_vel, r_goal[alive_idx]))
        rows["next_humans"].append(np.concatenate([new_hp, new_hv, np.full(hp.shape[:-1] + (1,), 0.3)], axis=-1))
        rows["terminal"].append(reached | collided)
        rows["timeout"].append(timeout)
        rows["episode"].append(alive_idx.astype(np.int64))
        rows["step"].append(np.full(alive_idx.size, t, dtype=np.int64))
        r_pos[alive_idx], r_vel[alive_idx] = new_pos, new_vel
        h_pos[alive_idx], h_vel[alive_idx] = new_hp, new_hv
        alive[alive_idx[reached | collided]] = False

    cat = {k: np.concatenate(v, axis=0) for k, v in rows.items()}
    order = np.lexsort((cat["step"], cat["episode"]))
    cat = {k: v[order] for k, v in cat.items()}
    m = order.size
    mask = np.ones((m, n_humans), dtype=bool)
    return TransitionArrays(
        robot=cat["robot"].astype(np.float32),
        humans=cat["humans"].astype(np.float32),
        human_mask=mask,
        action=cat["action"].astype(np.int64),
        reward=cat["reward"].astype(np.float32),
        next_robot=cat["next_robot"].astype(np.float32),
        next_humans=cat["next_humans"].astype(np.float32),
        next_human_mask=mask.copy(),
        terminal=cat["terminal"].astype(bool),
        timeout=cat["timeout"].astype(bool),
        episode=cat["episode"].astype(np.int64),
        step=cat["step"].astype(np.int64),
        dt=dt,
    )
