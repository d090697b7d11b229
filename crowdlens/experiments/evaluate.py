"""``crowdlens evaluate``: one method on one scenario, every episode recorded and tabulated.

A run directory holds ``episodes.parquet``, ``summary.parquet``, ``manifest.json``,
optionally ``steps.parquet`` and ``latents.parquet``, and ``recordings/`` with one Rerun file
per episode plus the shared blueprint ``crowdlens.rbl``. It is assembled in a temporary
sibling directory and renamed into place at the end, so a directory under its final name is
always complete.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl
import torch

from crowdlens import __version__
from crowdlens.config import SimConfig, config_hash, to_dict
from crowdlens.eval.controllers import LEARNED, METHODS, LDMGate, LearnedController, RuleController
from crowdlens.eval.metrics import (
    MANIFEST_KEY,
    episode_recording_id,
    episodes_frame,
    steps_frame,
    summarize,
    write_parquet_atomic,
)
from crowdlens.eval.records import EvalEpisode
from crowdlens.eval.runner import RunResult, run_method
from crowdlens.provenance import CrowdlensError, build_manifest
from crowdlens.seeding import episode_seeds
from crowdlens.sim.rollout import Controller
from crowdlens.sim.summary import make_policy
from crowdlens.train.checkpoint import Checkpoint
from crowdlens.train.cql import load_ensemble, load_policy
from crowdlens.train.ldm import load_ldm
from crowdlens.viz.blueprints import save_blueprint
from crowdlens.viz.rerun_log import write_episode_recording

DEFAULT_EVAL_SEED = 100_000
"""Test episodes start here, far from the dataset seeds (0, 1, … by default)."""
RecordMode = Literal["all", "failures", "none"]


@dataclass(frozen=True, kw_only=True, slots=True)
class EvalConfig:
    """One evaluation run."""

    method: str
    """``cql``, ``cql-ldm``, ``cql-esm``, ``cql-esm-ne``, ``force`` or ``orca``."""
    sim: SimConfig = field(default_factory=SimConfig)
    episodes: int = 500
    seed: int = DEFAULT_EVAL_SEED
    """Episode i of the run has episode seed ``seed + i``; must not overlap the training data's."""
    k: float = -0.5
    """``cql-ldm``: δ = m + k·σ (paper Table I: k = −0.5)."""
    novelty_threshold: float | None = None
    """``cql-esm-ne``: fall back when the ensemble's std of Q at the chosen action reaches this."""
    record: RecordMode = "all"
    """Which episodes get a Rerun recording."""
    save_steps: bool = False
    """Write ``steps.parquet`` (per step: G, δ, novelty, controller, action)."""
    save_latents: bool = False
    """Write ``latents.parquet`` (the policy's latent h at every step) and ``trajectories.parquet``
    (every agent's position) for the recorded episodes — the material of the paper's Table III."""
    batch_size: int = 500
    """Episodes stepped together."""
    ct_samples: int = 4
    """States per episode timed at batch 1 for CT."""
    threads: int = 1
    """torch threads; one thread gives the lowest batch-1 latency on this class of CPU."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.episodes < 1:
            raise ValueError("episodes must be at least 1")
        if self.record not in ("all", "failures", "none"):
            raise ValueError("record must be all, failures or none")


@dataclass(frozen=True, slots=True)
class Checkpoints:
    """Paths of the models a method needs (None where unused)."""

    policy: Path | None = None
    ldm: Path | None = None
    ensemble: Path | None = None


@dataclass(frozen=True, slots=True)
class EvalOutcome:
    """What ``evaluate`` wrote and how long it took."""

    out_dir: Path
    summary: pl.DataFrame
    timings: dict[str, float]


def _seed_ranges(ckpt: Checkpoint) -> list[tuple[int, int]]:
    return [(int(a), int(b)) for a, b in ckpt.meta.get("dataset_episode_seeds", [])]


def check_seed_overlap(cfg: EvalConfig, checkpoints: Sequence[Checkpoint]) -> None:
    """Refuse test seeds that a model was trained on."""
    first, last = cfg.seed, cfg.seed + cfg.episodes
    for ckpt in checkpoints:
        for start, stop in _seed_ranges(ckpt):
            if start < last and first < stop:
                raise CrowdlensError(
                    f"test seeds {first}..{last - 1} overlap the training episodes {start}..{stop - 1} of "
                    f"{ckpt.path.name}; choose another --seed (e.g. {DEFAULT_EVAL_SEED})"
                )


def _require(value: Path | None, option: str, method: str) -> Path:
    if value is None:
        raise CrowdlensError(f"method {method} needs {option}")
    return value


def build_controller(cfg: EvalConfig, paths: Checkpoints) -> tuple[Controller, dict[str, Any]]:
    """The method's controller and a description of the models behind it (for the manifest)."""
    fallback = make_policy("force", cfg.sim)
    if cfg.method not in LEARNED:
        for option, value in (("--policy", paths.policy), ("--ldm", paths.ldm), ("--ensemble", paths.ensemble)):
            if value is not None:
                raise CrowdlensError(f"method {cfg.method} takes no {option}")
        return RuleController(make_policy(cfg.method, cfg.sim)), {"encoder": None, "inputs": {}}
    if cfg.method in ("cql", "cql-ldm"):
        policy = load_policy(_require(paths.policy, "--policy", cfg.method))
        gate = None
        checkpoints = [policy.checkpoint]
        if cfg.method == "cql-ldm":
            ldm = load_ldm(_require(paths.ldm, "--ldm", cfg.method), policy=policy.checkpoint)
            gate = LDMGate(network=ldm.net, m=ldm.stats.mean, sigma=ldm.stats.std, k=cfg.k)
            checkpoints.append(ldm.checkpoint)
        elif paths.ldm is not None:
            raise CrowdlensError("method cql takes no --ldm; use cql-ldm")
        if paths.ensemble is not None:
            raise CrowdlensError(f"method {cfg.method} takes no --ensemble")
        controller = LearnedController(policies=[policy.net], fallback=fallback, gate=gate, keep_latents=cfg.save_latents)
        encoder = policy.encoder
    else:
        ensemble = load_ensemble(_require(paths.ensemble, "--ensemble", cfg.method))
        if paths.policy is not None or paths.ldm is not None:
            raise CrowdlensError(f"method {cfg.method} takes --ensemble only")
        threshold = cfg.novelty_threshold if cfg.method == "cql-esm-ne" else None
        controller = LearnedController(
            policies=list(ensemble.members), fallback=fallback, novelty_threshold=threshold, keep_latents=cfg.save_latents
        )
        checkpoints = [ensemble.checkpoint]
        encoder = ensemble.encoder
    check_seed_overlap(cfg, checkpoints)
    inputs = {ckpt.path.name: ckpt.sha256 for ckpt in checkpoints}
    return controller, {"encoder": encoder, "inputs": inputs}


def validate_options(cfg: EvalConfig, *, k_given: bool) -> None:
    """Refuse option combinations that make no sense for the method."""
    if k_given and cfg.method != "cql-ldm":
        raise CrowdlensError(f"--k sets the LDM threshold; method {cfg.method} has no LDM (use --method cql-ldm)")
    if cfg.method == "cql-esm-ne" and cfg.novelty_threshold is None:
        raise CrowdlensError("method cql-esm-ne needs --novelty (the novelty threshold)")
    if cfg.method != "cql-esm-ne" and cfg.novelty_threshold is not None:
        raise CrowdlensError(f"--novelty is the ESM-NE threshold; method {cfg.method} has no novelty gate")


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
        positions = np.concatenate([rec.robot[:, None, 0:2], rec.humans[:, :, 0:2]], axis=1)  # (T+1, A, 2)
        radii = np.concatenate([rec.robot[:, None, 4], rec.humans[:, :, 4]], axis=1)
        steps, agents = positions.shape[:2]
        controller = np.concatenate([ep.controller, ep.controller[-1:]]) if rec.length else np.zeros(1, dtype=np.int8)
        frames.append(
            pl.DataFrame(
                {
                    "episode_seed": np.full(steps * agents, rec.episode_seed, dtype=np.int64),
                    "step": np.repeat(np.arange(steps, dtype=np.int32), agents),
                    "agent": np.tile(np.arange(agents, dtype=np.int16), steps),
                    "x": positions[..., 0].ravel().astype(np.float32),
                    "y": positions[..., 1].ravel().astype(np.float32),
                    "radius": radii.ravel().astype(np.float32),
                    "fallback": np.repeat(controller == 1, agents),
                }
            )
        )
    schema = {
        "episode_seed": pl.Int64, "step": pl.Int32, "agent": pl.Int16,
        "x": pl.Float32, "y": pl.Float32, "radius": pl.Float32, "fallback": pl.Boolean,
    }  # fmt: skip
    return pl.concat(frames) if frames else pl.DataFrame(schema=schema)


def evaluate(
    cfg: EvalConfig,
    paths: Checkpoints,
    out_dir: str | Path,
    *,
    k_given: bool = False,
    on_episode_end: Callable[[int], None] | None = None,
    on_recording: Callable[[int], None] | None = None,
) -> EvalOutcome:
    """Run one evaluation and write its directory (see the module docstring).

    Raises:
        CrowdlensError: the out directory exists, a checkpoint is missing or mismatched, an
            option does not fit the method, or the test seeds overlap the training data.
    """
    final = Path(out_dir)
    if final.exists():
        raise CrowdlensError(f"{final} already exists; choose another --out or remove it")
    validate_options(cfg, k_given=k_given)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    controller, models = build_controller(cfg, paths)
    timings["load_s"] = time.perf_counter() - start

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        result: RunResult = run_method(
            cfg.sim,
            cfg.method,
            controller,
            episode_seeds(cfg.seed, cfg.episodes),
            novelty_threshold=cfg.novelty_threshold if cfg.method == "cql-esm-ne" else None,
            batch_size=cfg.batch_size,
            ct_samples=cfg.ct_samples,
            ct_seed=cfg.seed,
            on_episode_end=on_episode_end,
        )
    finally:
        torch.set_num_threads(previous_threads)
    timings["rollout_s"] = result.rollout_seconds
    timings["ct_timing_s"] = result.ct_seconds

    run_id = final.name
    k = cfg.k if cfg.method == "cql-ldm" else None
    threshold = cfg.novelty_threshold if cfg.method == "cql-esm-ne" else None
    manifest = build_manifest(
        kind="eval",
        config=to_dict(cfg),
        config_hash=config_hash(cfg),
        seed=cfg.seed,
        inputs=models["inputs"],
        extra={"run_id": run_id, "method": cfg.method, "encoder": models["encoder"]},
    )
    metadata = {MANIFEST_KEY: json.dumps(manifest, sort_keys=True)}

    final.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".part", dir=final.parent))
    try:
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
            relative = f"recordings/{cfg.method}-s{seed}.rrd"
            write_episode_recording(
                ep,
                staging / relative,
                recording_id=episode_recording_id(run_id, cfg.sim.scenario, cfg.method, seed),
                properties={"run_id": run_id, "encoder": models["encoder"], "k": k, "novelty_threshold": threshold},
            )
            recording_paths.append(relative)
            if on_recording is not None:
                on_recording(1)
        timings["recordings_s"] = time.perf_counter() - start

        start = time.perf_counter()
        episodes_df = episodes_frame(
            result.episodes,
            run_id=run_id,
            encoder=models["encoder"],
            scenario=cfg.sim.scenario,
            humans=cfg.sim.n_humans,
            k=k,
            novelty_threshold=threshold,
            recording_paths=recording_paths,
        )
        write_parquet_atomic(episodes_df, staging / "episodes.parquet", metadata)
        summary = summarize(episodes_df)
        write_parquet_atomic(summary, staging / "summary.parquet", metadata)
        if cfg.save_steps:
            write_parquet_atomic(steps_frame(result.episodes, run_id=run_id), staging / "steps.parquet", metadata)
        if cfg.save_latents:
            write_parquet_atomic(_latents_frame(result.episodes, recorded), staging / "latents.parquet", metadata)
            write_parquet_atomic(_trajectories_frame(result.episodes, recorded), staging / "trajectories.parquet", metadata)
        timings["tables_s"] = time.perf_counter() - start
        manifest["timings"] = timings
        manifest["crowdlens_version"] = __version__
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        staging.rename(final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return EvalOutcome(out_dir=final, summary=summary, timings=timings)
