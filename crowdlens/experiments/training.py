"""Trainings as tasks: the pipeline's ``TrainJob`` and ``crowdlens train policy|ensemble --seeds`` on any backend.

A seed list is one training per seed, each into ``OUT/s<seed>/`` (a normal run directory),
side by side on local worker processes or as Ray tasks (one task per training, declaring its
torch threads as its CPUs). A rerun is a resume: a finished seed whose checkpoint was trained
with the same configuration, settings and data is skipped, an interrupted one continues from
its resume state, and a finished one made otherwise is refused unless ``overwrite``. Results
are the same on every backend: a training's numbers depend only on its seed, data, config and
thread count, never on what runs beside it.

On a cluster the output path must be a shared filesystem: each task writes its run directory
itself (checkpoints are written atomically where the training ran, as locally).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from crowdlens.config import Backend, CQLConfig, FlowConfig, LDMConfig, TrainSettings
from crowdlens.data.loader import dataset_inputs, expand_paths, load_dataset, read_info
from crowdlens.errors import CrowdlensError
from crowdlens.experiments.tasks import Task, TaskEvent, run_tasks
from crowdlens.locks import owned_directory
from crowdlens.train.artifacts import describe, trained_otherwise
from crowdlens.train.checkpoint import read_checkpoint
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm
from crowdlens.train.loop import remove_training_outputs

SeedKind = Literal["policy", "ensemble"]
"""The trainings a seed list runs: policies, or whole ensembles (each seed an ensemble's first member's)."""


@dataclass(frozen=True, slots=True)
class TrainJob:
    """One training: ``policy``, ``ensemble``, ``flow`` or ``ldm`` into ``out_dir`` (resumable).

    ``policy`` is the policy a flow or LDM is built on, or the one an ensemble reuses as member 0.
    """

    kind: str
    datasets: tuple[Path, ...]
    out_dir: Path
    cfg: CQLConfig | FlowConfig | LDMConfig
    settings: TrainSettings
    seed: int
    policy: Path | None = None
    flow: Path | None = None

    def __call__(self) -> None:
        dataset = load_dataset(list(self.datasets))
        kw: dict[str, Any] = {
            "dataset_hashes": dataset.inputs,
            "dataset_environments": dataset.environments,
            "resume": True,
            "progress": False,
            "threads": self.settings.threads,
            "out_dir": self.out_dir,
            "seed": self.seed,
        }
        if self.kind == "policy":
            assert isinstance(self.cfg, CQLConfig)
            train_policy(dataset.transitions, self.cfg, encoder=self.settings.encoder, **kw)
        elif self.kind == "ensemble":
            assert isinstance(self.cfg, CQLConfig)
            members = self.settings.ensemble_members
            train_ensemble(dataset.transitions, self.cfg, encoder=self.settings.encoder, members=members, first_member=self.policy, **kw)
        elif self.kind == "flow":
            assert isinstance(self.cfg, FlowConfig) and self.policy is not None
            train_flow(self.policy, dataset.transitions, self.cfg, **kw)
        elif self.kind == "ldm":
            assert isinstance(self.cfg, LDMConfig) and self.policy is not None and self.flow is not None
            train_ldm(self.policy, self.flow, dataset.transitions, self.cfg, **kw)
        else:
            raise ValueError(f"unknown training {self.kind!r}")


def set_args(cfg: Any, base: Any) -> str:
    """``--set field=value`` for every field of ``cfg`` that differs from ``base`` (the defaults)."""
    parts = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if value != getattr(base, f.name):
            text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
            parts.append(f"--set {f.name}={text}")
    return (" " + " ".join(parts)) if parts else ""


def seed_dir(out: Path, seed: int) -> Path:
    """The run directory of one seed of a seed list."""
    return out / f"s{seed}"


def _differs(checkpoint: Path, kind: SeedKind, cfg: CQLConfig, settings: TrainSettings, seed: int, data: dict[str, str]) -> str | None:
    """Why a finished checkpoint is not the training asked for (None: it is)."""
    meta = describe(read_checkpoint(checkpoint, kind=kind))
    reason = trained_otherwise(meta, cfg, encoder=settings.encoder, datasets=data)
    if reason is not None:
        return reason
    if meta.seed != seed:
        return "seed"
    if kind == "ensemble" and len(meta.members) != settings.ensemble_members:
        return "ensemble size"
    return None


def train_seeds(
    kind: SeedKind,
    datasets: Sequence[Path],
    cfg: CQLConfig,
    settings: TrainSettings,
    seeds: Sequence[int],
    out: str | Path,
    *,
    backend: Backend | None = None,
    overwrite: bool = False,
    on_event: Callable[[TaskEvent], None] | None = None,
) -> list[Path]:
    """Train ``kind`` once per seed into ``OUT/s<seed>/`` on ``backend``; the checkpoints, in seed order.

    Each training uses ``settings.threads`` torch threads (1 if None: the runner fills the cores
    with trainings instead, so no result depends on what runs beside it).

    Raises:
        CrowdlensError: another run holds ``out``, a finished seed was trained otherwise (and
            ``overwrite`` is not given), a dataset is unreadable, or a training failed with a
            user error.
    """
    if not seeds or len(set(seeds)) != len(seeds):
        raise CrowdlensError("--seeds needs distinct seeds, e.g. --seeds 0,1,2")
    if kind == "ensemble":  # member k of the ensemble of seed s trains with seed s + k
        span, ordered = settings.ensemble_members, sorted(seeds)
        close = [(a, b) for a, b in zip(ordered, ordered[1:], strict=False) if b - a < span]
        if close:
            a, b = close[0]
            raise CrowdlensError(
                f"the ensembles of seeds {a} and {b} would share members (member k uses seed + k, {span} members); "
                f"space --seeds at least {span} apart, e.g. {a},{a + span}"
            )
    backend = backend or Backend()
    root = Path(out)
    # Each file is checked before any work, and its hash is what a finished seed must match; the
    # transitions themselves are loaded by each training, not here.
    data = dataset_inputs([read_info(path) for path in expand_paths(datasets)])
    threads = settings.threads or 1
    fixed = dataclasses.replace(settings, threads=threads)
    checkpoint_name = f"{kind}.safetensors"
    with owned_directory(root):
        tasks = []
        for seed in seeds:
            run_dir = seed_dir(root, seed)
            checkpoint = run_dir / checkpoint_name
            if checkpoint.is_file():
                reason = _differs(checkpoint, kind, cfg, fixed, seed, data)
                if reason is not None and not overwrite:
                    raise CrowdlensError(
                        f"{run_dir} was trained with other {reason}; pass --overwrite to retrain it, or choose another --out"
                    )
                if reason is not None:
                    remove_training_outputs(run_dir)
            members = f" --members {fixed.ensemble_members}" if kind == "ensemble" else ""
            command = (
                f"crowdlens train {kind} --dataset {' --dataset '.join(str(p) for p in datasets)} --encoder {fixed.encoder}"
                f"{members} --seed {seed} --out {run_dir}{set_args(cfg, CQLConfig())} --threads {threads}"
            )
            job = TrainJob(kind, tuple(Path(p) for p in datasets), run_dir, cfg, fixed, seed)
            tasks.append(Task(f"train {kind} s{seed}", checkpoint, command, job, cpus=threads))
        run_tasks(tasks, workers=backend.workers, on_event=on_event, backend=backend.kind, address=backend.address)
    return [t.output for t in tasks]
