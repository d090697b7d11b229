"""``crowdlens evaluate``: one method on one scenario, every episode recorded and tabulated.

A run directory holds ``episodes.parquet``, ``summary.parquet``, ``manifest.json``,
optionally ``steps.parquet`` and ``latents.parquet``, and ``recordings/`` with one Rerun file
per episode plus the shared blueprint ``crowdlens.rbl``. It is assembled in a temporary
sibling directory and renamed into place at the end, so a directory under its final name is
always complete; the final name is held (``crowdlens.locks.owned_path``) from the first check to
the rename, so a second run on it is refused at once.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl

from crowdlens import __version__
from crowdlens.config import DEFAULT_EVAL_SEED, EvalConfig, RecordMode, SimConfig, config_hash, sim_differences, to_dict
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CheckpointPaths, MethodSpec, Models, load_models
from crowdlens.eval.metrics import (
    MANIFEST_KEY,
    TRAJECTORIES_SCHEMA,
    RunKeys,
    episode_recording_id,
    episodes_frame,
    steps_frame,
    summarize,
    write_parquet_atomic,
)
from crowdlens.eval.records import EvalEpisode
from crowdlens.eval.runner import RunResult, run_method
from crowdlens.locks import owned_path
from crowdlens.provenance import build_manifest, file_sha256, staged_directory
from crowdlens.seeding import episode_seeds
from crowdlens.sim.observe import position, radius
from crowdlens.train.header import read_description
from crowdlens.train.resources import torch_threads
from crowdlens.viz.blueprints import save_blueprint
from crowdlens.viz.rerun_log import write_episode_recording

if TYPE_CHECKING:
    from crowdlens.train.checkpoint import Checkpoint


@dataclass(frozen=True, slots=True)
class EvalOutcome:
    """What ``evaluate`` wrote and how long it took."""

    out_dir: Path
    summary: pl.DataFrame
    timings: dict[str, float]


def run_config(method: MethodSpec, cfg: EvalConfig) -> dict[str, Any]:
    """What identifies an evaluation run: the method with its parameters and the evaluation config."""
    return {"method": method.to_dict(), "eval": cfg}


def check_seed_overlap(first: int, episodes: int, checkpoints: Sequence[Checkpoint]) -> None:
    """Refuse episode seeds ``first`` … ``first + episodes − 1`` that a model was trained on."""
    for ckpt in checkpoints:
        check_trained_on(first, episodes, ckpt.path.name, ckpt.meta)


def check_trained_on(first: int, episodes: int, name: str, description: Mapping[str, Any]) -> None:
    """Refuse episode seeds ``first`` … ``first + episodes − 1`` inside the training episodes that the
    checkpoint ``name``'s JSON ``description`` records (``dataset_episode_seeds``, half-open ranges)."""
    last = first + episodes
    for start, stop in description.get("dataset_episode_seeds", []):
        if int(start) < last and first < int(stop):
            raise CrowdlensError(
                f"test seeds {first}..{last - 1} overlap the training episodes {start}..{int(stop) - 1} of "
                f"{name}; choose another --seed (e.g. {DEFAULT_EVAL_SEED})"
            )


def environment_notes(
    sim: SimConfig, descriptions: Sequence[tuple[str, Mapping[str, Any]]], known: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """Say which checkpoints were trained in an environment other than ``sim``, and how it differed.

    Args:
        sim: the environment about to be evaluated.
        descriptions: (checkpoint name, its JSON description) of each model the method uses.
        known: dataset sha256 → its simulator config, for checkpoints written before crowdlens
            recorded their training environment (``crowdlens.shipped.shipped_dataset_environments``).

    Returns:
        One sentence per distinct difference (the checkpoints that share it named together); none
        when every checkpoint was trained in ``sim`` or records no environment it can be compared by.
    """
    grouped: dict[str, list[str]] = {}
    for name, description in descriptions:
        recorded = _training_environments(description, known)
        differences = {dataset: sim_differences(env, sim) for dataset, env in recorded.items()}
        if not differences or not all(differences.values()):
            continue
        dataset = min(differences, key=lambda key: len(differences[key]))  # the closest training environment
        fields = ", ".join(f"{field} ({old!r} there, {new!r} here)" for field, (old, new) in differences[dataset].items())
        where = dataset if len(recorded) == 1 else f"{dataset} (the closest of its {len(recorded)} training datasets)"
        grouped.setdefault(f"in another environment than this one: {where} differs in {fields}", []).append(name)
    return [f"{' and '.join(names)} {'was' if len(names) == 1 else 'were'} trained {text}" for text, names in grouped.items()]


def _training_environments(description: Mapping[str, Any], known: Mapping[str, Mapping[str, Any]]) -> dict[str, Mapping[str, Any]]:
    """Dataset name → simulator config a checkpoint's JSON description records, else those ``known``
    by its datasets' hashes; empty when neither says (or the description is malformed: loading the
    checkpoint reports that)."""
    recorded = description.get("dataset_environments")
    if isinstance(recorded, dict) and recorded and all(isinstance(env, dict) for env in recorded.values()):
        return {str(dataset): env for dataset, env in recorded.items()}
    datasets = description.get("datasets")
    if not isinstance(datasets, dict):
        return {}
    return {str(dataset): known[sha] for dataset, sha in datasets.items() if isinstance(sha, str) and sha in known}


def checkpoint_environment_notes(sim: SimConfig, files: Sequence[tuple[str, Path]], known: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """:func:`environment_notes` of checkpoint files given as (kind, path), read from their headers
    alone (an unreadable file is skipped: loading it reports what is wrong). Each is named by its
    file name, or by its path where two share a name."""
    found = [read_description(path, kind) for kind, path in files]
    readable = [entry for entry in found if entry is not None]
    names = [file.name for file, _ in readable]
    return environment_notes(
        sim, [(file.name if names.count(file.name) == 1 else str(file), description) for file, description in readable], known
    )


def check_calibration_overlap(first: int, episodes: int, calibration: Path) -> None:
    """Refuse episode seeds ``first`` … ``first + episodes − 1`` that ``calibration`` chose its threshold on."""
    # Imported here: calibrate runs its episodes through this module.
    from crowdlens.experiments.calibrate import read_calibration

    start, stop = read_calibration(calibration).seeds
    last = first + episodes
    if start < last and first < stop:
        raise CrowdlensError(
            f"test seeds {first}..{last - 1} overlap the calibration episodes {start}..{stop - 1} of {calibration.name}, "
            "so its threshold was chosen on the test episodes; choose another --seed or calibrate on other seeds"
        )


def _recorded(episodes: Sequence[EvalEpisode], mode: RecordMode) -> list[bool]:
    if mode == "none":
        return [False] * len(episodes)
    if mode == "failures":
        return [ep.record.outcome != "success" for ep in episodes]
    return [True] * len(episodes)


def _latents_frame(episodes: Sequence[EvalEpisode], recorded: Sequence[bool]) -> pl.DataFrame:
    rows_seed, rows_step, rows_h = [], [], []
    for ep, keep in zip(episodes, recorded, strict=True):
        if keep and ep.latents is not None:
            t = ep.latents.shape[0]
            rows_seed.append(np.full(t, ep.record.episode_seed, dtype=np.int64))
            rows_step.append(np.arange(t, dtype=np.int32))
            rows_h.append(ep.latents)
    if not rows_h:
        return pl.DataFrame(schema={"episode_seed": pl.Int64, "step": pl.Int32, "latent": pl.List(pl.Float32)})
    latents = np.concatenate(rows_h)
    return pl.DataFrame(
        {
            "episode_seed": np.concatenate(rows_seed),
            "step": np.concatenate(rows_step),
            "latent": pl.Series(latents).cast(pl.Array(pl.Float32, latents.shape[1])),
        }
    )


def _trajectories_frame(episodes: Sequence[EvalEpisode], recorded: Sequence[bool]) -> pl.DataFrame:
    """Long table of every agent's position at every step of the recorded episodes (agent 0 = robot)."""
    frames = []
    for ep, keep in zip(episodes, recorded, strict=True):
        if not keep:
            continue
        rec = ep.record
        positions = np.concatenate([position(rec.robot)[:, None], position(rec.humans)], axis=1)  # (T+1, A, 2)
        radii = np.concatenate([radius(rec.robot)[:, None], radius(rec.humans)], axis=1)
        steps, agents = positions.shape[:2]
        controller = np.concatenate([ep.controller, ep.controller[-1:]]) if rec.length else np.zeros(1, dtype=np.int8)
        frames.append(
            pl.DataFrame(
                {
                    "episode_seed": np.full(steps * agents, rec.episode_seed, dtype=np.int64),
                    "step": np.repeat(np.arange(steps, dtype=np.int32), agents),
                    "agent": np.tile(np.arange(agents, dtype=np.int16), steps),
                    "x_m": positions[..., 0].ravel().astype(np.float32),
                    "y_m": positions[..., 1].ravel().astype(np.float32),
                    "radius_m": radii.ravel().astype(np.float32),
                    "fallback": np.repeat(controller == 1, agents),
                }
            )
        )
    return pl.concat(frames) if frames else TRAJECTORIES_SCHEMA.to_frame()


def evaluate(
    method: MethodSpec,
    cfg: EvalConfig,
    paths: CheckpointPaths,
    out_dir: str | Path,
    *,
    on_episode_end: Callable[[int], None] | None = None,
    on_recording: Callable[[int], None] | None = None,
    calibration: Path | None = None,
) -> EvalOutcome:
    """Run one evaluation and write its directory (see the module docstring).

    Args:
        method: the method and its parameters.
        cfg: the environment, episodes and outputs.
        paths: the checkpoints given (exactly those the method needs).
        out_dir: the run directory to create; its name is the run id.
        on_episode_end, on_recording: progress callbacks.
        calibration: the ``crowdlens calibrate`` file the method's threshold comes from (named,
            with its hash, in the manifest and the recordings).

    Raises:
        CrowdlensError: the out directory exists or another run is writing it, a checkpoint is
            missing, superfluous or mismatched, or the test seeds overlap the training data or
            the calibration episodes.
    """
    final = Path(out_dir)
    with owned_path(final):  # held from the check to the rename: a second evaluate of this --out is refused at once
        if os.path.lexists(final):
            raise CrowdlensError(f"{final} already exists; choose another --out or remove it")
        return _evaluate_into(final, method, cfg, paths, on_episode_end=on_episode_end, on_recording=on_recording, calibration=calibration)


def _evaluate_into(
    final: Path,
    method: MethodSpec,
    cfg: EvalConfig,
    paths: CheckpointPaths,
    *,
    on_episode_end: Callable[[int], None] | None,
    on_recording: Callable[[int], None] | None,
    calibration: Path | None,
) -> EvalOutcome:
    """:func:`evaluate` once ``final`` is held and absent."""
    timings: dict[str, float] = {}
    start = time.perf_counter()
    models: Models = load_models(method, paths)
    check_seed_overlap(cfg.seed, cfg.episodes, models.checkpoints)
    if calibration is not None:
        check_calibration_overlap(cfg.seed, cfg.episodes, calibration)
    controller = method.controller(models, cfg.sim, keep_latents=cfg.save_latents)
    thresholds = method.thresholds(models)
    timings["load_s"] = time.perf_counter() - start

    with torch_threads(cfg.threads if method.needs else None):  # a rule-based method runs (and imports) no torch
        result: RunResult = run_method(
            cfg.sim,
            method.name,
            controller,
            episode_seeds(cfg.seed, cfg.episodes),
            novelty_threshold=thresholds.novelty_threshold,
            batch_size=cfg.batch_size,
            ct_samples=cfg.ct_samples,
            ct_seed=cfg.seed,
            on_episode_end=on_episode_end,
        )
    timings["rollout_s"] = result.rollout_seconds
    timings["ct_timing_s"] = result.ct_seconds

    run_id = final.name
    identity = run_config(method, cfg)
    manifest = build_manifest(
        kind="eval",
        config=to_dict(identity),
        config_hash=config_hash(identity),
        seed=cfg.seed,
        inputs={ckpt.path.name: ckpt.sha256 for ckpt in models.checkpoints}
        | ({calibration.name: file_sha256(calibration)} if calibration is not None else {}),
        extra={
            "run_id": run_id,
            "calibration": None if calibration is None else str(calibration),
            "method": method.name,
            "encoder": models.encoder,
            "k": thresholds.k,
            "delta": thresholds.delta,
            "novelty_threshold": thresholds.novelty_threshold,
        },
    )
    metadata = {MANIFEST_KEY: json.dumps(manifest, sort_keys=True)}

    with staged_directory(final) as staging:
        start = time.perf_counter()
        recorded = _recorded(result.episodes, cfg.record)
        recording_paths: list[str | None] = []
        if any(recorded):
            save_blueprint(staging / "recordings")
        for ep, keep in zip(result.episodes, recorded, strict=True):
            if not keep:
                recording_paths.append(None)
                continue
            seed = ep.record.episode_seed
            relative = f"recordings/{method.name}-s{seed}.rrd"
            write_episode_recording(
                ep,
                staging / relative,
                recording_id=episode_recording_id(run_id, cfg.sim.scenario, method.name, seed),
                properties={
                    "run_id": run_id,
                    "encoder": models.encoder,
                    "k": thresholds.k,
                    "novelty_threshold": thresholds.novelty_threshold,
                    "delta": thresholds.delta,
                    "calibration": None if calibration is None else calibration.name,
                },
                private_directory=True,
            )
            recording_paths.append(relative)
            if on_recording is not None:
                on_recording(1)
        timings["recordings_s"] = time.perf_counter() - start

        start = time.perf_counter()
        keys = RunKeys(
            run_id=run_id,
            method=method.name,
            encoder=models.encoder,
            scenario=cfg.sim.scenario,
            humans=cfg.sim.n_humans,
            k=thresholds.k,
            delta_nats=thresholds.delta,
            novelty_threshold=thresholds.novelty_threshold,
        )
        episodes_df = episodes_frame(result.episodes, keys, recording_paths=recording_paths)
        write_parquet_atomic(episodes_df, staging / "episodes.parquet", metadata)
        summary = summarize(episodes_df)
        write_parquet_atomic(summary, staging / "summary.parquet", metadata)
        if cfg.save_steps:
            write_parquet_atomic(steps_frame(result.episodes, keys), staging / "steps.parquet", metadata)
        if cfg.save_latents:
            write_parquet_atomic(_latents_frame(result.episodes, recorded), staging / "latents.parquet", metadata)
            write_parquet_atomic(_trajectories_frame(result.episodes, recorded), staging / "trajectories.parquet", metadata)
        timings["tables_s"] = time.perf_counter() - start
        manifest["timings"] = timings
        manifest["crowdlens_version"] = __version__
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        try:
            staging.rename(final)
        except OSError:
            if not final.exists():
                raise
            # Another run finished the same directory while this one ran: keep its complete result.
            raise CrowdlensError(
                f"{final} was written by another run while this one ran; that run's results are kept and this one's discarded"
            ) from None
    return EvalOutcome(out_dir=final, summary=summary, timings=timings)


@dataclass(frozen=True, slots=True)
class EvaluateJob:
    """``crowdlens evaluate`` of one cell, as a picklable task (sweep and reproduce workers)."""

    method: MethodSpec
    cfg: EvalConfig
    paths: CheckpointPaths
    out: Path
    calibration: Path | None = None

    def __call__(self) -> None:
        evaluate(self.method, self.cfg, self.paths, self.out, calibration=self.calibration)
