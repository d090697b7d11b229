"""The data side of training: TransitionArrays → torch tensors, batches, splits and seed streams.

States become CrowdNav's ego-centric rows (``crowdlens.models.inputs.ego_tensor``) once, for the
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
from crowdlens.errors import CrowdlensError
from crowdlens.models.inputs import ego_tensor
from crowdlens.models.q_network import QNetwork
from crowdlens.seeding import named_rng
from crowdlens.sim.actions import N_ACTIONS, action_velocities, goal_frame_actions
from crowdlens.sim.observe import goal_heading, v_pref

# Named random streams of a training run (``crowdlens.seeding.named_rng``).
STREAM_INIT = "torch_init"
STREAM_BATCH = "batch"
STREAM_SPLIT = "heldout_split"

CHUNK_SIZE = 4096
"""Rows per no-grad forward pass when a whole dataset is evaluated."""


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


def transition_tensors(transitions: TransitionArrays, gamma: float) -> TransitionTensors:
    """Ego rows, masks and per-step discounts of every transition.

    Args:
        transitions: world-frame transitions (see ``TransitionArrays``).
        gamma: discount per second at v_pref; the step discount is gamma^(dt·v_pref) with v_pref
            the robot's preferred speed [paper eq. 1].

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
    speed = v_pref(transitions.robot).astype(np.float64)
    heading = goal_heading(transitions.robot)
    action = goal_frame_actions(action_velocities(world_action, speed), speed, heading)
    for name, robot, humans, mask in (
        ("state", transitions.robot, transitions.humans, transitions.human_mask),
        ("next state", transitions.next_robot, transitions.next_humans, transitions.next_human_mask),
    ):
        if not (np.isfinite(robot).all() and np.isfinite(humans[mask]).all()):
            raise CrowdlensError(f"the dataset holds a non-finite {name}")
    discount = np.power(gamma, transitions.dt * speed).astype(np.float32)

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


def episode_ranges(episode: NDArray[np.integer] | Tensor) -> tuple[tuple[int, int], ...]:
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
    return tuple((start, stop) for start, stop in ranges)


def in_chunks(fn: Callable[[Tensor], Tensor], index: Tensor, chunk_size: int) -> Tensor:
    """Concatenate ``fn(index[k:k + chunk_size])`` over chunks, under ``torch.no_grad``."""
    outputs: list[Tensor] = []
    with torch.no_grad():
        for start in range(0, int(index.shape[0]), chunk_size):
            outputs.append(fn(index[start : start + chunk_size]))
    return torch.cat(outputs, dim=0)


def dataset_q_values(net: QNetwork, obs: Tensor, mask: Tensor, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """Q(s, ·) (M, A) of a whole dataset's states, in no-grad chunks."""
    index = torch.arange(obs.shape[0])
    return in_chunks(lambda idx: net.q_values(obs[idx], mask[idx]), index, chunk_size)


def dataset_latents(net: QNetwork, obs: Tensor, mask: Tensor, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """h = f_θ(s) (M, latent_dim) of a whole dataset's states, in no-grad chunks."""
    index = torch.arange(obs.shape[0])
    return in_chunks(lambda idx: net.latent(obs[idx], mask[idx]), index, chunk_size)
