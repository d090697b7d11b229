"""The one training loop: resume, logging cadence, sinks, timers, progress and the final checkpoint.

CQL, the flow and the LDM each implement :class:`Algorithm` — one gradient step, the row logged
every ``log_every`` steps, and their resumable state — and hand it to :meth:`TrainingRun.fit`.
The run owns everything around the steps:

* the run directory: ``<kind>.safetensors``, ``metrics.parquet`` (long table step, name, value)
  and ``train.rrd`` (the same series as a Rerun recording), written once at the end;
* the resumable state in ``<out>/.crowdlens-resume/`` every ``checkpoint_every`` steps, removed
  when the run completes; a resumed run replays the logged rows and continues bit-exactly
  (batches and noise are keyed by step);
* the manifest (config, hash, seed, inputs, versions, torch threads) and the fingerprint that
  refuses a resume state of another run;
* the progress bar on stderr, the per-phase timer and the torch thread lease.

Logged rows are means over the steps since the previous row, so a checkpoint must close a log
interval (``checkpoint_every`` a multiple of ``log_every``) for a resumed run to log exactly
what an uninterrupted one logs.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor

from crowdlens.config import config_hash, to_dict
from crowdlens.errors import CrowdlensError
from crowdlens.provenance import build_manifest
from crowdlens.train.artifacts import CheckpointMeta, Parent
from crowdlens.train.checkpoint import (
    clear_resume_state,
    load_resume_state,
    run_fingerprint,
    save_checkpoint,
    save_resume_state,
)
from crowdlens.train.resources import thread_lease
from crowdlens.train.sinks import (
    MetricSink,
    MetricsLog,
    ParquetSink,
    PhaseTimer,
    RerunSink,
    RunningMeans,
    TrainProgress,
    format_status,
)

logger = logging.getLogger(__name__)

RESUME_DIR = ".crowdlens-resume"
"""The run directory's subdirectory that holds resumable state (crowdlens owns this name)."""


@dataclass(frozen=True, slots=True)
class LoopState:
    """What an algorithm saves to be resumed: module tensors, optimizer state, loop-specific JSON."""

    tensors: dict[str, Tensor]
    optimizer: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)


class Algorithm(Protocol):
    """One training algorithm as the loop drives it."""

    status_keys: tuple[str, ...]
    """Metric names shown in the progress bar."""

    def update(self, step: int) -> Mapping[str, Tensor]:
        """Run gradient step ``step`` (0-based); return its detached scalar metrics."""
        ...

    def log_row(self, step: int, means: dict[str, float]) -> dict[str, float]:
        """The row logged after ``step`` steps from the means of the interval (may evaluate)."""
        ...

    def stopped(self) -> bool:
        """True once training should end early (e.g. no held-out improvement)."""
        ...

    def state(self) -> LoopState:
        """The state to resume from."""
        ...

    def restore(self, state: LoopState) -> None:
        """Continue from a saved state."""
        ...


@dataclass(frozen=True, slots=True)
class Schedule:
    """The step budget and cadences of a run."""

    total_steps: int
    log_every: int
    checkpoint_every: int


@dataclass(frozen=True, slots=True)
class TrainResult:
    """What a training produced.

    Attributes:
        kind: ``policy``, ``ensemble``, ``flow`` or ``ldm``.
        checkpoint: the checkpoint file; sha256 its hash.
        meta: its description.
        wall_time_s: seconds, including data preparation and writing.
        timing_s: seconds per phase (sample, forward, backward, optimizer, eval, labels, …).
        threads: torch threads used.
        metrics_path: ``metrics.parquet``; recording_path: ``train.rrd``.
        summary_keys: the final metrics ``summary`` shows.
    """

    kind: str
    checkpoint: Path
    sha256: str
    meta: CheckpointMeta
    wall_time_s: float
    timing_s: dict[str, float]
    threads: int
    metrics_path: Path
    recording_path: Path
    summary_keys: tuple[str, ...] = ()

    @property
    def steps(self) -> int:
        return self.meta.steps

    @property
    def final_metrics(self) -> Mapping[str, float]:
        return self.meta.final_metrics

    def summary(self) -> dict[str, Any]:
        """A flat, printable summary."""
        out: dict[str, Any] = {"kind": self.kind, "steps": self.meta.steps, "seed": self.meta.seed}
        if self.meta.model.encoder is not None:
            out["encoder"] = self.meta.model.encoder
        if self.meta.members:
            out["seeds"] = [m.seed for m in self.meta.members]
        out.update({key: self.meta.final_metrics[key] for key in self.summary_keys if key in self.meta.final_metrics})
        out["threads"] = self.threads
        out["wall_time_s"] = round(self.wall_time_s, 1)
        out["checkpoint"] = str(self.checkpoint)
        return out


TRAINING_OUTPUTS = ("*.safetensors", "metrics.parquet", "train.rrd", RESUME_DIR)
"""What a training writes into its run directory (glob patterns): all ``overwrite`` may remove."""


def claim_out_dir(out_dir: str | Path, *, resume: bool, overwrite: bool, ignore: Collection[str] = ()) -> Path:
    """Check that ``out_dir`` can take a training, before any work, without touching what it holds.

    An existing non-empty directory is refused unless ``resume`` (continue the training in it)
    or ``overwrite`` (replace the files a training writes, :data:`TRAINING_OUTPUTS`, and keep
    everything else). Nothing is removed here: the new training's files replace the old ones
    atomically when it finishes, and :func:`remove_replaced_outputs` then removes the earlier
    training's other files, so a training refused or failed later (a mismatched ``--policy``, an
    interrupt) loses nothing. The nearest existing directory on the path is checked for writing
    (nothing is created here), so an unwritable path fails now rather than at the final save.
    Files named in ``ignore`` (a run's lock file) do not make the directory non-empty.

    Raises:
        CrowdlensError: both flags are given, the path is a file, the directory holds files and
            neither flag is given, or it cannot be written.
    """
    if resume and overwrite:
        raise CrowdlensError("pass --resume (continue the training in --out) or --overwrite (replace it), not both")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CrowdlensError(f"{out} exists and is not a directory; choose another --out")
    if out.is_dir() and any(p.name not in ignore for p in out.iterdir()) and not resume and not overwrite:
        raise CrowdlensError(
            f"{out} is not empty; pass --resume to continue the training in it, --overwrite to replace its "
            "training files, or choose another --out"
        )
    # Probe without creating anything: a command that fails later leaves no empty directory behind.
    ancestor = out
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CrowdlensError(f"cannot write to {out}: {ancestor} is not a directory")
    read_only = bool(os.statvfs(ancestor).f_flag & os.ST_RDONLY)
    if read_only or not os.access(ancestor, os.W_OK | os.X_OK):
        raise CrowdlensError(f"cannot write to {out}: {ancestor} is not writable")
    return out


def remove_training_outputs(out_dir: str | Path, *, keep: Sequence[Path] = ()) -> list[Path]:
    """Remove the files a training wrote into ``out_dir`` (:data:`TRAINING_OUTPUTS`) but ``keep``; returns them."""
    kept = set(keep)
    removed = [path for pattern in TRAINING_OUTPUTS for path in Path(out_dir).glob(pattern) if path not in kept]
    for path in removed:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    return removed


def remove_replaced_outputs(result: TrainResult) -> list[Path]:
    """After an ``overwrite`` training: remove the earlier training's files that ``result`` did not
    rewrite (e.g. its ``ensemble.safetensors`` when a policy replaced it); returns them."""
    written = (result.checkpoint, result.metrics_path, result.recording_path)
    return remove_training_outputs(result.checkpoint.parent, keep=written)


class TrainingRun:
    """The shell around one training (see the module docstring); use it as a context manager.

    Args:
        kind: checkpoint kind.
        out_dir: the run directory (created).
        config: the resolved training config.
        seed: the training seed (for an ensemble, its first member's).
        datasets: dataset file name → sha256.
        dataset_environments: dataset file name → its simulator config (recorded in the checkpoint).
        parents: role → parent checkpoint.
        resume: continue from the saved state if there is one.
        progress: show a progress bar on stderr.
        sinks: extra metric sinks (the Parquet and Rerun sinks are always attached).
        threads: torch threads (None: the cores no other crowdlens training holds).
        label: progress-bar label.
        identity: further values that identify the run (e.g. the encoder, the member seeds).
    """

    def __init__(
        self,
        *,
        kind: str,
        out_dir: str | Path,
        config: Any,
        seed: int,
        datasets: Mapping[str, str],
        dataset_environments: Mapping[str, Mapping[str, Any]] | None = None,
        parents: Mapping[str, Parent] | None = None,
        resume: bool = False,
        progress: bool = True,
        sinks: Sequence[MetricSink] = (),
        threads: int | None = None,
        label: str | None = None,
        identity: Mapping[str, Any] | None = None,
    ) -> None:
        self.kind = kind
        self.out_dir = Path(out_dir)
        self.config = config
        self.seed = seed
        self.datasets = dict(datasets)
        self.dataset_environments = {name: dict(sim) for name, sim in (dataset_environments or {}).items()}
        self.parents = dict(parents or {})
        self.resume = resume
        self.progress = progress
        self.label = label or kind
        self.timer = PhaseTimer()
        self.resume_dir = self.out_dir / RESUME_DIR
        self._threads_requested = threads
        self._extra_sinks = list(sinks)
        identity = dict(identity or {})
        cfg_dict = to_dict(config)
        parent_records = {role: {"kind": p.kind, "sha256": p.sha256, "file": p.file} for role, p in self.parents.items()}
        self.fingerprint = run_fingerprint(
            kind=kind, config=cfg_dict, seed=seed, datasets=self.datasets, parents=parent_records, **identity
        )
        self._identity = identity
        self._start = time.perf_counter()
        self._stack = contextlib.ExitStack()
        self.threads = 0
        self.manifest: dict[str, Any] = {}
        self.log = MetricsLog([])

    def __enter__(self) -> TrainingRun:
        self.threads = self._stack.enter_context(thread_lease(self._threads_requested))
        self.manifest = build_manifest(
            kind=self.kind,
            config=to_dict(self.config),
            config_hash=config_hash(self.config),
            seed=self.seed,
            inputs={**self.datasets, **{role: p.sha256 for role, p in self.parents.items()}},
            extra={"torch": torch.__version__, "torch_threads": self.threads, **self._identity},
        )
        parent_tag = "".join(f"-{p.sha256[:8]}" for p in self.parents.values())
        recording_id = f"{self.kind}-{config_hash(self.config)}-s{self.seed}{parent_tag}"
        self.log = MetricsLog(
            [
                ParquetSink(self.out_dir / "metrics.parquet", self.manifest),
                RerunSink(self.out_dir / "train.rrd", recording_id=recording_id),
                *self._extra_sinks,
            ]
        )
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time a block under ``name`` (data preparation, final evaluation …)."""
        with self.timer(name):
            yield

    def fit(self, algo: Algorithm, schedule: Schedule) -> int:
        """Run (or resume) the steps of ``schedule``; returns the number of steps completed."""
        start = 0
        if self.resume:
            state = load_resume_state(self.resume_dir, fingerprint=self.fingerprint)
            if state is not None:
                algo.restore(LoopState(tensors=state.tensors, optimizer=state.optimizer, extra=state.extra))
                self.log.replay(state.rows)
                start = state.step
                logger.info("resuming %s in %s at step %d", self.kind, self.out_dir, start)
            else:
                logger.info("no resume state in %s; starting from step 0", self.resume_dir)
        else:
            clear_resume_state(self.resume_dir)  # a state of an earlier, abandoned run of this directory
        total, done = schedule.total_steps, start
        means = RunningMeans()
        with TrainProgress(self.label, total, enabled=self.progress, completed=start) as bar:
            for step in range(start, total):
                if algo.stopped():
                    break
                means.add(algo.update(step))
                done = step + 1
                if done % schedule.log_every == 0 or done == total:
                    self.log.write(done, algo.log_row(done, means.pop()))
                    bar.update(done, format_status(self.log.last, algo.status_keys))
                if done % schedule.checkpoint_every == 0 and done < total and not algo.stopped():
                    with self.timer("checkpoint"):
                        saved = algo.state()
                        save_resume_state(
                            self.resume_dir,
                            fingerprint=self.fingerprint,
                            step=done,
                            tensors=saved.tensors,
                            optimizer=saved.optimizer,
                            rows=self.log.rows,
                            extra=saved.extra,
                        )
        return done

    def finish(self, tensors: Mapping[str, Tensor], meta: CheckpointMeta, *, summary_keys: Sequence[str] = ()) -> TrainResult:
        """Write ``<kind>.safetensors`` and the metric files, drop the resume state; the result."""
        checkpoint = self.out_dir / f"{self.kind}.safetensors"
        with self.timer("write"):
            sha = save_checkpoint(checkpoint, kind=self.kind, tensors=tensors, meta=meta.to_json())
            self.log.close()
            clear_resume_state(self.resume_dir)
        wall = time.perf_counter() - self._start
        logger.info("trained %s in %.1f s: %s", self.kind, wall, checkpoint)
        return TrainResult(
            kind=self.kind,
            checkpoint=checkpoint,
            sha256=sha,
            meta=meta,
            wall_time_s=wall,
            timing_s=self.timer.as_dict(),
            threads=self.threads,
            metrics_path=self.out_dir / "metrics.parquet",
            recording_path=self.out_dir / "train.rrd",
            summary_keys=tuple(summary_keys),
        )

    def describe(self, **fields: Any) -> CheckpointMeta:
        """A checkpoint description of this run: its kind, config, seed, datasets, parents and manifest."""
        return CheckpointMeta(
            kind=self.kind,
            config=to_dict(self.config),
            config_hash=config_hash(self.config),
            seed=self.seed,
            datasets=self.datasets,
            dataset_environments=self.dataset_environments,
            parents=self.parents,
            manifest=self.manifest,
            **fields,
        )
