"""Demonstration datasets (paper §V.B): an expert robot over seeded episodes, written to MCAP.

The robot is driven by the ORCA expert (or the social-force policy) and its velocity is
quantized to the nearest of the 81 actions *before* it is executed, so the recorded action
index is exactly what the robot did. Human actions are quantized the same way by default
("to add suboptimality"). Every episode is recorded whatever its outcome. Episodes are
stepped together in batches and each batch is written as soon as it is simulated; the file
appears under its final name only once it is complete (``crowdlens.provenance.atomic_path``).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdlens.config import GENERATE_BATCH_SIZE, GENERATE_WORKERS, GenerateConfig, config_hash, to_dict, to_json
from crowdlens.data.mcap_io import DatasetWriter
from crowdlens.errors import CrowdlensError
from crowdlens.locks import owned_path
from crowdlens.provenance import atomic_path, build_manifest, file_sha256
from crowdlens.seeding import episode_seeds
from crowdlens.sim.actions import unit_action_table
from crowdlens.sim.observe import HUMAN_FIELDS, ROBOT_FIELDS
from crowdlens.sim.policies import make_policy
from crowdlens.sim.rollout import OUTCOMES, Controller, EpisodeRecord, policy_controller, run_episodes

GENERATOR = "crowdlens generate"


def default_output_path(cfg: GenerateConfig, root: str | os.PathLike[str] = "datasets") -> Path:
    """``datasets/generate-<scenario><humans>-<config hash>-s<seed>.mcap`` (style §2.4 rule 6)."""
    return Path(root) / f"generate-{cfg.sim.scenario}{cfg.sim.n_humans}-{config_hash(cfg)}-s{cfg.seed}.mcap"


def dataset_metadata(cfg: GenerateConfig) -> dict[str, str]:
    """The generator's part of the ``crowdlens.dataset`` record (the writer adds counts and hash).

    No timestamps and no paths, so the same command gives the same bytes.
    """
    manifest = build_manifest(kind="dataset", config=to_dict(cfg), config_hash=config_hash(cfg), seed=cfg.seed)
    metadata = {key: value if isinstance(value, str) else json.dumps(value, sort_keys=True) for key, value in manifest.items()}
    metadata.update(
        config=to_json(cfg),
        generator=GENERATOR,
        expert=cfg.expert,
        scenario=cfg.sim.scenario,
        n_humans=str(cfg.sim.n_humans),
        dt=repr(cfg.sim.dt),
        robot_fields=",".join(ROBOT_FIELDS),
        human_fields=",".join(HUMAN_FIELDS),
        # rounded so that last-ulp differences between libm builds do not change the bytes
        action_table=json.dumps(np.round(unit_action_table(), 12).tolist()),
    )
    return metadata


def expert_controller(cfg: GenerateConfig) -> Controller:
    """The expert with quantized execution: it returns the 81-action velocities and their indices."""
    expert = make_policy(cfg.expert, cfg.sim, safety_space=cfg.expert_safety_space, social_force=cfg.social_force)
    return policy_controller(expert, quantize=True)


def _simulate_part(cfg: GenerateConfig, seeds: NDArray[np.int64]) -> list[EpisodeRecord]:
    return run_episodes(cfg.sim, expert_controller(cfg), seeds, batch_size=len(seeds))


def simulate(
    cfg: GenerateConfig,
    seeds: Sequence[int] | NDArray[np.integer],
    *,
    workers: int = 1,
    controller: Controller | None = None,
    on_episode_end: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    """Run the episodes of ``seeds`` as one batch, or split in contiguous parts over ``workers`` processes.

    Episodes are independent of their batch, so the records are the same either way (in ``seeds`` order).
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    if workers <= 1 or len(seeds) < 2:
        ctrl = controller if controller is not None else expert_controller(cfg)
        return run_episodes(cfg.sim, ctrl, seeds, batch_size=max(1, len(seeds)), on_episode_end=on_episode_end)
    if controller is not None:
        raise ValueError("a custom controller runs in this process only (workers=1)")
    parts = [p for p in np.array_split(seeds, min(workers, len(seeds))) if len(p)]
    # fork shares the loaded numba kernels; spawn would re-import and reload them in every worker.
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    results: list[list[EpisodeRecord]] = [[] for _ in parts]
    with ProcessPoolExecutor(max_workers=len(parts), mp_context=multiprocessing.get_context(method)) as pool:
        futures = {pool.submit(_simulate_part, cfg, part): i for i, part in enumerate(parts)}
        for future in as_completed(futures):
            i = futures[future]
            results[i] = future.result()
            if on_episode_end is not None:
                on_episode_end(len(results[i]))
    return [record for part in results for record in part]


@dataclass(frozen=True, slots=True)
class GenerateReport:
    """What ``generate_dataset`` wrote, with the time it spent (wall clock, never written to the file).

    Attributes:
        path: the dataset file.
        episodes, transitions: counts (transitions exclude the final observations).
        outcomes: episodes per outcome (success / collision / timeout).
        mean_length: mean episode length (steps).
        content_sha256: the content hash in the metadata.
        file_sha256: sha256 of the file's bytes.
        size_bytes: file size.
        config_hash: ``crowdlens.config.config_hash`` of the GenerateConfig.
        simulate_s, write_s: seconds spent simulating and encoding + writing.
    """

    path: Path
    episodes: int
    transitions: int
    outcomes: dict[str, int]
    mean_length: float
    content_sha256: str
    file_sha256: str
    size_bytes: int
    config_hash: str
    simulate_s: float
    write_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "episodes": self.episodes,
            "transitions": self.transitions,
            "outcomes": dict(self.outcomes),
            "mean_length": self.mean_length,
            "content_sha256": self.content_sha256,
            "file_sha256": self.file_sha256,
            "size_bytes": self.size_bytes,
            "config_hash": self.config_hash,
            "simulate_s": self.simulate_s,
            "write_s": self.write_s,
        }


def check_target(path: Path, cfg: GenerateConfig, *, overwrite: bool) -> None:
    """Refuse to replace anything at ``path`` but a crowdlens dataset, and one of another configuration unless ``overwrite``.

    A user's file is never overwritten. A dataset of the same configuration is the same episodes
    (regenerating it is harmless); one of another configuration may be what checkpoints were
    trained on (they record its hash), so it is replaced only when asked.

    Raises:
        CrowdlensError: ``path`` is a directory, a special file or a file that is not a crowdlens
            dataset, or a dataset of another configuration and ``overwrite`` is False.
    """
    from crowdlens.data.loader import read_info

    if not os.path.lexists(path):
        return
    if not path.is_file() or path.is_symlink():
        raise CrowdlensError(f"{path} exists and is not a regular file; choose another --out")
    try:
        info = read_info(path)
    except CrowdlensError:
        raise CrowdlensError(f"{path} exists and is not a crowdlens dataset; refusing to replace it (choose another --out)") from None
    if not overwrite and info.metadata.get("config_hash") != config_hash(cfg):
        raise CrowdlensError(
            f"{path} holds a dataset of another configuration ({info.episodes} episodes, seed {info.config.get('seed')}); "
            "pass --overwrite to replace it, or choose another --out"
        )


def generate_dataset(
    path: str | os.PathLike[str],
    cfg: GenerateConfig,
    *,
    workers: int = GENERATE_WORKERS,
    batch_size: int = GENERATE_BATCH_SIZE,
    controller: Controller | None = None,
    on_episode_end: Callable[[int], None] | None = None,
    overwrite: bool = False,
) -> GenerateReport:
    """Simulate ``cfg.episodes`` demonstrations and write them to ``path`` (MCAP), atomically.

    Args:
        path: output file; its directory is created. Replaced only when the new file is complete,
            and only if it is a crowdlens dataset of the same configuration, or of any with
            ``overwrite`` (:func:`check_target`). Held for the whole run (:func:`owned_path`):
            a second generate of the same path is refused while this one runs.
        cfg: what to generate.
        workers: processes per batch (1: this process).
        batch_size: episodes stepped together; each batch is written before the next starts.
        controller: replaces the expert (tests, custom experts); it must return quantized
            velocities and their action indices, like ``expert_controller``.
        on_episode_end: progress callback, called with the number of episodes just finished.
        overwrite: replace a crowdlens dataset of another configuration at ``path``.

    Returns:
        Counts, hashes and timings.
    """
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    outcomes = dict.fromkeys(OUTCOMES, 0)
    total_steps = 0
    simulate_s = write_s = 0.0
    # Held from the check to the rename, so no other generate replaces the file in between.
    with owned_path(path) as final:
        check_target(final, cfg, overwrite=overwrite)
        with atomic_path(final) as tmp:
            with open(tmp, "wb") as stream:
                writer = DatasetWriter(stream, viz_topics=cfg.viz_topics)
                for start in range(0, len(seeds), batch_size):
                    t0 = time.perf_counter()
                    records = simulate(
                        cfg,
                        seeds[start : start + batch_size],
                        workers=workers,
                        controller=controller,
                        on_episode_end=on_episode_end,
                    )
                    t1 = time.perf_counter()
                    for record in records:
                        writer.write_episode(record)
                        outcomes[record.outcome] += 1
                        total_steps += record.length
                    simulate_s += t1 - t0
                    write_s += time.perf_counter() - t1
                t1 = time.perf_counter()
                totals = writer.finish(dataset_metadata(cfg))
                write_s += time.perf_counter() - t1
            sha256 = file_sha256(tmp)
        size_bytes = final.stat().st_size
    return GenerateReport(
        path=final,
        episodes=totals.episodes,
        transitions=totals.transitions,
        outcomes=outcomes,
        mean_length=total_steps / max(1, totals.episodes),
        content_sha256=totals.content_sha256,
        file_sha256=sha256,
        size_bytes=size_bytes,
        config_hash=config_hash(cfg),
        simulate_s=simulate_s,
        write_s=write_s,
    )
