"""``crowdlens data export``: the same transitions as a Minari dataset or a d3rlpy MDPDataset.

Observations are float32, in the layouts of the Gymnasium env (``crowdlens.gym``, built by
``crowdlens.sim.observe.observation_array``):

* ``ego`` (default): CrowdNav's ego-centric rows (``crowdlens.sim.observe.ego_rows``, frame at
  the robot with x toward its goal), (N, 13) per observation; rows of padding humans (files
  with fewer humans) are all zeros. This is the input the paper's value networks see, and it
  is invariant to where the scene is.
* ``joint``: the raw world-frame joint state, the robot's 9 fields then N × 5 human fields
  (``ROBOT_FIELDS``, ``HUMAN_FIELDS``), (9 + 5N,); padding humans zero. Lossless; ego rows
  derive from it.

A Minari dataset carries the env as its ``env_spec`` (``crowdlens/CrowdNav-v0`` with the files'
simulator config and the observation layout as kwargs), so ``dataset.recover_environment()``
returns the env the demonstrations came from, and its observation space is the dataset's.
d3rlpy gets the observations flattened (N·13 values for ``ego``), the input its MLP encoders take.

Flags: terminated = collision or goal (an MDP terminal), truncated = timeout (the state is
not terminal; bootstrap from the final observation).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from crowdlens import __version__
from crowdlens.config import DEFAULT_OBSERVATION, SimConfig
from crowdlens.data.loader import EPISODE_FILE_STRIDE, LoadedDataset, PathsLike, load_dataset
from crowdlens.data.transitions import TransitionArrays
from crowdlens.errors import CrowdlensError
from crowdlens.locks import owned_path
from crowdlens.sim.actions import N_ACTIONS
from crowdlens.sim.observe import ObservationKind, observation_array

Observation = ObservationKind
Format = Literal["minari", "d3rlpy"]
EXTRAS = {"minari": "crowdlens[minari]", "d3rlpy": "crowdlens[d3rlpy]"}


@dataclass(frozen=True, slots=True)
class Episodes:
    """Per-episode arrays in the Minari convention (T + 1 observations, T of everything else)."""

    ids: list[int]
    seeds: list[int]
    observations: list[NDArray[np.float32]]
    actions: list[NDArray[np.int64]]
    rewards: list[NDArray[np.float32]]
    terminations: list[NDArray[np.bool_]]
    truncations: list[NDArray[np.bool_]]


def split_episodes(transitions: TransitionArrays, kind: Observation) -> Episodes:
    """Cut the transitions into episodes (contiguous runs of one episode id) with final observations."""
    obs = observation_array(transitions.robot, transitions.humans, kind, transitions.human_mask)
    next_obs = observation_array(transitions.next_robot, transitions.next_humans, kind, transitions.next_human_mask)
    ep = transitions.episode
    bounds = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True]).tolist()
    out = Episodes([], [], [], [], [], [], [])
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        out.ids.append(int(ep[lo]))
        out.seeds.append(int(ep[lo]) % EPISODE_FILE_STRIDE)
        out.observations.append(np.concatenate([obs[lo:hi], next_obs[hi - 1 : hi]]))
        out.actions.append(transitions.action[lo:hi])
        out.rewards.append(transitions.reward[lo:hi])
        out.terminations.append(transitions.terminal[lo:hi])
        out.truncations.append(transitions.timeout[lo:hi])
    return out


def _require(package: str, fmt: str) -> Any:
    import importlib

    try:
        return importlib.import_module(package)
    except ImportError:
        raise CrowdlensError(f"--format {fmt} needs the optional extra: pip install '{EXTRAS[fmt]}'") from None


@contextlib.contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at ``root`` for the duration of the block (it reads the variable at call time)."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    # Absolute: Minari joins a relative root onto paths already under it (out/.minari-x/.../out/.minari-x/...).
    os.environ["MINARI_DATASETS_PATH"] = str(root.absolute())
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


@dataclass(frozen=True, slots=True)
class ExportReport:
    """What an export wrote: the output path, counts and the observation layout."""

    format: str
    path: Path
    dataset_id: str | None
    episodes: int
    transitions: int
    observation: str
    observation_shape: tuple[int, ...]
    env_id: str | None = None
    """The Gymnasium env a Minari dataset recovers (None for d3rlpy)."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": self.format,
            "path": str(self.path),
            "dataset_id": self.dataset_id,
            "episodes": self.episodes,
            "transitions": self.transitions,
            "observation": self.observation,
            "observation_shape": list(self.observation_shape),
            "env_id": self.env_id,
        }


DATASET_ID = re.compile(r"(?:[A-Za-z0-9][A-Za-z0-9_.-]*/)*[A-Za-z0-9][A-Za-z0-9_.-]*-v\d+")
"""Minari's ``[namespace/]name-v<version>``, each part a plain name (no ``..``, no absolute path)."""


def check_dataset_id(dataset_id: str) -> None:
    """Refuse an id that is not Minari's form or would leave the output directory when joined to it.

    Raises:
        CrowdlensError: the id is malformed.
    """
    if DATASET_ID.fullmatch(dataset_id) is None or any(part in (".", "..") for part in dataset_id.split("/")):
        raise CrowdlensError(
            f"dataset id {dataset_id!r} is not of the form [namespace/]name-v<version> (letters, digits, _ . -); e.g. crowdlens/circle4-v0"
        )


def default_dataset_id(loaded: LoadedDataset) -> str:
    """``crowdlens/<first file's stem>-v0`` (Minari's ``namespace/name-vN`` syntax)."""
    stem = "".join(c if c.isalnum() or c in "_" else "_" for c in loaded.files[0].path.stem)
    return f"crowdlens/{stem}-v0"


def common_sim_config(loaded: LoadedDataset) -> SimConfig:
    """The simulator config every file was generated with (the env a Minari dataset recovers).

    Raises:
        CrowdlensError: the files were generated with different simulator configs.
    """
    configs = [info.generate_config().sim for info in loaded.files]
    for info, cfg in zip(loaded.files[1:], configs[1:], strict=True):
        if cfg != configs[0]:
            raise CrowdlensError(
                f"{info.path} and {loaded.files[0].path} were generated with different simulator configs; "
                "one Minari dataset recovers one environment, so export them separately"
            )
    return configs[0]


def export_minari(
    paths: PathsLike,
    out_dir: str | os.PathLike[str],
    *,
    observation: Observation = DEFAULT_OBSERVATION,
    dataset_id: str | None = None,
) -> ExportReport:
    """Write a Minari dataset under ``out_dir`` (used as ``MINARI_DATASETS_PATH``).

    Load it with ``MINARI_DATASETS_PATH=out_dir`` and ``minari.load_dataset(dataset_id)``. The
    dataset is built in a temporary directory beside it and moved into place when complete.
    """
    minari = _require("minari", "minari")
    from gymnasium import spaces
    from minari.data_collector import EpisodeBuffer

    from crowdlens.gym import env_spec, observation_space

    loaded = load_dataset(paths)
    sim = common_sim_config(loaded)
    episodes = split_episodes(loaded.transitions, observation)
    dataset_id = dataset_id or default_dataset_id(loaded)
    check_dataset_id(dataset_id)
    spec = env_spec(sim, observation)
    space = observation_space(sim.n_humans, observation)
    if episodes.observations[0].shape[1:] != space.shape:
        raise CrowdlensError(f"observations of shape {episodes.observations[0].shape[1:]} do not fit the env's {space.shape}")
    buffers = [
        EpisodeBuffer(
            id=i,
            seed=seed,
            observations=obs,
            actions=actions,
            rewards=rewards,
            terminations=terms,
            truncations=truncs,
        )
        for i, (seed, obs, actions, rewards, terms, truncs) in enumerate(
            zip(
                episodes.seeds,
                episodes.observations,
                episodes.actions,
                episodes.rewards,
                episodes.terminations,
                episodes.truncations,
                strict=True,
            )
        )
    ]
    info = loaded.files[0]
    root = Path(out_dir)
    final = root / dataset_id
    # Held from the check to the rename: no other export of this id replaces it in between. Directories it
    # created stay only with the dataset in them (an interrupted or failed export leaves none).
    with owned_path(final):
        if final.exists():
            raise CrowdlensError(f"{final}: a Minari dataset with this id exists; remove it or pass --dataset-id")
        with tempfile.TemporaryDirectory(prefix=".minari-", dir=root) as tmp:
            with _minari_root(Path(tmp)), warnings.catch_warnings():
                # Minari's advice for hub uploads (code permalink, e-mail) does not apply to a local export.
                warnings.filterwarnings("ignore", message=".*(code_permalink|author_email).*")
                minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=spec,
                    eval_env=spec,
                    observation_space=space,
                    action_space=spaces.Discrete(N_ACTIONS),
                    requirements=[f"crowdlens=={__version__}", "gymnasium>=1.0"],
                    algorithm_name=f"{info.metadata.get('expert', 'orca')} expert, quantized to 81 actions",
                    author="crowdlens",
                    description=(
                        f"crowdlens demonstrations exported from {', '.join(f.path.name for f in loaded.files)} "
                        f"(content sha256 {info.content_sha256[:12]}); observation '{observation}' "
                        f"({_observation_doc(observation)})"
                    ),
                    data_format="arrow",
                )
            namespace_file = Path(tmp) / dataset_id.split("/")[0] / "namespace_metadata.json"
            if namespace_file.exists() and not (root / dataset_id.split("/")[0] / "namespace_metadata.json").exists():
                shutil.copy2(namespace_file, root / dataset_id.split("/")[0] / "namespace_metadata.json")
            os.replace(Path(tmp) / dataset_id, final)
    return ExportReport("minari", final, dataset_id, len(buffers), len(loaded.transitions), observation, space.shape, spec.id)


def _observation_doc(kind: Observation) -> str:
    if kind == "ego":
        return "N x 13 ego-centric rows of crowdlens.sim.observe.EGO_FIELDS; padding rows zero"
    return "robot (px, py, vx, vy, radius, gx, gy, v_pref, theta) then N x (px, py, vx, vy, radius), world frame"


def d3rlpy_arrays(episodes: Episodes) -> dict[str, NDArray[Any]]:
    """Flat MDPDataset arrays (observations, actions, rewards, terminals, timeouts).

    d3rlpy stores no next observation: it takes row t + 1 of the same episode, so an episode
    cut by a timeout loses its last transition. Timed-out episodes therefore get one extra
    row holding their final observation (action 0, reward 0) that carries the timeout flag;
    d3rlpy drops that row as a transition and keeps all T real ones. Terminated episodes end
    on their terminal row, which d3rlpy keeps (with no bootstrap).
    """
    obs, actions, rewards, terminals, timeouts = [], [], [], [], []
    for o, a, r, term in zip(episodes.observations, episodes.actions, episodes.rewards, episodes.terminations, strict=True):
        length = len(a)
        ended_by_timeout = not bool(term[-1])
        rows = length + 1 if ended_by_timeout else length
        obs.append(o[:rows].reshape(rows, -1))  # flat rows: d3rlpy's MLP encoders take vectors
        actions.append(np.r_[a, 0] if ended_by_timeout else a)
        rewards.append(np.r_[r, 0.0] if ended_by_timeout else r)
        terminal = np.zeros(rows, dtype=np.float32)
        timeout = np.zeros(rows, dtype=np.float32)
        if ended_by_timeout:
            timeout[-1] = 1.0  # also covers a truncation flag missing on a malformed episode
        else:
            terminal[-1] = 1.0
        terminals.append(terminal)
        timeouts.append(timeout)
    return {
        "observations": np.concatenate(obs).astype(np.float32),
        "actions": np.concatenate(actions).astype(np.int64),
        "rewards": np.concatenate(rewards).astype(np.float32),
        "terminals": np.concatenate(terminals),
        "timeouts": np.concatenate(timeouts),
    }


def export_d3rlpy(paths: PathsLike, out_dir: str | os.PathLike[str], *, observation: Observation = DEFAULT_OBSERVATION) -> ExportReport:
    """Write ``out_dir/<first file's stem>.h5``, a d3rlpy ``MDPDataset`` (ReplayBuffer.dump format).

    Load it with ``d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())``. An
    existing file of that name is refused, as an existing Minari dataset id is.
    """
    _require("d3rlpy", "d3rlpy")
    from d3rlpy import ActionSpace
    from d3rlpy.dataset import MDPDataset

    from crowdlens.provenance import atomic_path

    loaded = load_dataset(paths)
    final = Path(out_dir) / f"{loaded.files[0].path.stem}.h5"
    with owned_path(final):  # held from the check to the rename: no other export replaces the file in between
        if os.path.lexists(final):
            raise CrowdlensError(f"{final} already exists; choose another --out or remove it")
        episodes = split_episodes(loaded.transitions, observation)
        arrays = d3rlpy_arrays(episodes)
        # d3rlpy logs through structlog to stdout; stdout is for results, so its lines go to stderr.
        with contextlib.redirect_stdout(sys.stderr):
            dataset = MDPDataset(**arrays, action_space=ActionSpace.DISCRETE, action_size=N_ACTIONS)
        with atomic_path(final) as tmp, open(tmp, "w+b") as handle:  # h5py reads back while writing
            dataset.dump(handle)
    shape = (int(arrays["observations"].shape[1]),)
    return ExportReport("d3rlpy", final, None, len(episodes.ids), len(loaded.transitions), observation, shape)


def export(
    fmt: Format,
    paths: PathsLike,
    out_dir: str | os.PathLike[str],
    *,
    observation: Observation = DEFAULT_OBSERVATION,
    dataset_id: str | None = None,
) -> ExportReport:
    """Dispatch to ``export_minari`` / ``export_d3rlpy``."""
    if fmt == "minari":
        return export_minari(paths, out_dir, observation=observation, dataset_id=dataset_id)
    if fmt == "d3rlpy":
        return export_d3rlpy(paths, out_dir, observation=observation)
    raise ValueError(f"unknown format {fmt!r}")
