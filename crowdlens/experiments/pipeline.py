"""``crowdlens reproduce`` and ``crowdlens quickstart``: the whole method, stage by stage.

Tasks: generate the ORCA dataset → for every training seed, train the SARL and GCN policies,
the SARL ensemble, the flows and the LDMs (the default and, when a cell needs it, the paper's),
benchmark the SARL detectors and calibrate the thresholds of the calibrated cells → sample training
latents → evaluate every cell of the protocol (learned cells once per seed) → write the report.
Every task writes its output atomically and is skipped when the output exists, so an
interrupted run resumes where it stopped (training itself resumes from its last checkpoint).
Tasks run in worker processes, as many at a time as there are cores, each with its fixed
thread count (``crowdlens.experiments.tasks``). ``reproduce.json`` records the config, the
equivalent command of each task and its wall time.

Layout of ``<out>``::

    data/circle4.mcap
    models/s<seed>/{sarl,gcn}/policy.safetensors, models/s<seed>/sarl-ensemble/ensemble.safetensors,
    models/s<seed>/{sarl,gcn}-flow/flow.safetensors, models/s<seed>/{sarl,gcn}-ldm/ldm.safetensors
    models/s<seed>/{sarl,gcn}-ldm-paper/ldm.safetensors   (the paper's LDM)
    models/s<seed>/calibration/<encoder>-<method>[-<ldm variant>].json   (``crowdlens calibrate``)
    models/train_latents.parquet   (the first seed's SARL policy on a sample of training states)
    detectors/s<seed>/...          (``crowdlens detectors`` on that seed's SARL models)
    eval/<cell>_s<seed>/...        (``crowdlens evaluate``: a learned cell, once per training seed)
    eval/<cell>/...                (a rule-based cell: force, orca)
    report/README.md + PNGs        (``crowdlens report``)
    reproduce.json
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from crowdlens import __version__
from crowdlens.config import (
    Backend,
    CalibrateConfig,
    CQLConfig,
    DetectorConfig,
    EvalConfig,
    FlowConfig,
    GenerateConfig,
    LDMConfig,
    PipelineConfig,
    config_hash,
    to_dict,
)
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import LoadedDataset, load_dataset
from crowdlens.errors import CrowdlensError
from crowdlens.eval.calibration import CalibrationTarget
from crowdlens.eval.methods import CQLESMNE, CQLLDM, CheckpointPaths, MethodSpec
from crowdlens.eval.metrics import write_parquet_atomic
from crowdlens.experiments.calibrate import apply_calibration, calibrate, read_calibration
from crowdlens.experiments.detectors import DetectorModels, benchmark_detectors
from crowdlens.experiments.evaluate import EvaluateJob, evaluate
from crowdlens.experiments.tasks import Task, TaskEvent, run_tasks
from crowdlens.experiments.training import TrainJob, set_args
from crowdlens.locks import owned_directory
from crowdlens.protocol.cells import LDM_VARIANTS, NOVELTY_QUANTILES, Cell, LDMVariant, protocol_cells, table3_cells, table_cells
from crowdlens.provenance import atomic_write_bytes, environment_facts, file_sha256, remove_stale_staging
from crowdlens.report.build import build_report
from crowdlens.report.load import read_ledger
from crowdlens.seeding import named_rng
from crowdlens.train.artifacts import load_ensemble, load_policy
from crowdlens.train.features import dataset_latents, transition_tensors

LATENT_SAMPLE = 2_000
"""Training states whose latents form the t-SNE background of Table III."""


def run_cells(run_dir: Path) -> list[Cell] | None:
    """The cells a run directory was made for (from its ``reproduce.json``), or None if unknown."""
    ledger = run_dir / "reproduce.json"
    data = read_ledger(ledger) if ledger.exists() else None
    if data is None:
        return None
    try:
        return protocol_cells(data["config"]["protocol"])
    except (KeyError, TypeError, AttributeError, ValueError, CrowdlensError):  # written by another crowdlens
        return None


# --------------------------------------------------------------------------- jobs (picklable: they run in worker processes)


@dataclass(frozen=True, slots=True)
class GenerateJob:
    """``crowdlens generate``: the demonstrations."""

    path: Path
    cfg: GenerateConfig

    def __call__(self) -> None:
        generate_dataset(self.path, self.cfg)


@dataclass(frozen=True, slots=True)
class SampleLatentsJob:
    """A sample of the policy's training latents: the t-SNE background of Table III."""

    data: Path
    policy: Path
    out: Path
    seed: int

    def __call__(self) -> None:
        policy = load_policy(self.policy)
        data = transition_tensors(load_dataset([self.data]).transitions, policy.config.gamma)
        rng = named_rng(self.seed, "tsne-latents")
        index = torch.from_numpy(np.sort(rng.choice(len(data), size=min(LATENT_SAMPLE, len(data)), replace=False)))
        latents = dataset_latents(policy.net, data.obs[index], data.mask[index]).numpy().astype(np.float32)
        frame = pl.DataFrame({"latent": pl.Series(latents).cast(pl.Array(pl.Float32, latents.shape[1]))})
        write_parquet_atomic(frame, self.out, {"crowdlens.policy_sha256": policy.checkpoint.sha256})


@dataclass(frozen=True, slots=True)
class CalibrateJob:
    """``crowdlens calibrate``: one seed's threshold of a detector, chosen on calibration episodes."""

    method: MethodSpec
    paths: CheckpointPaths
    target: CalibrationTarget
    cfg: CalibrateConfig
    out: Path

    def __call__(self) -> None:
        calibrate(self.method, self.paths, self.target, self.cfg, self.out)


@dataclass(frozen=True, slots=True)
class CalibratedEvaluateJob:
    """``crowdlens evaluate --calibration``: the threshold is read from the seed's calibration file
    when the task runs (the file is another task's output)."""

    method: str
    cfg: EvalConfig
    paths: CheckpointPaths
    calibration: Path
    out: Path

    def __call__(self) -> None:
        spec = apply_calibration(read_calibration(self.calibration), self.method, self.paths)
        evaluate(spec, self.cfg, self.paths, self.out, calibration=self.calibration)


@dataclass(frozen=True, slots=True)
class DetectorJob:
    """``crowdlens detectors``: one seed's SARL detectors on calibration episodes."""

    cfg: DetectorConfig
    models: DetectorModels
    out: Path
    threads: int

    def __call__(self) -> None:
        benchmark_detectors(self.cfg, self.models, self.out, threads=self.threads)


# --------------------------------------------------------------------------- the ledger


@dataclass
class Ledger:
    """``reproduce.json``: the config, the commands and the time of every stage (rewritten after each)."""

    path: Path
    cfg: PipelineConfig
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)
    """Task names in the graph's order (stages are listed in it, whatever order they ran in)."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Top-level facts recomputed at the end of every run (dataset, models, novelty thresholds)."""

    @classmethod
    def open(cls, path: Path, cfg: PipelineConfig) -> Ledger:
        ledger = cls(path, cfg)
        if path.exists():
            old = read_ledger(path)
            if old is None:
                raise CrowdlensError(f"{path} is not a crowdlens run ledger; remove it or choose another --out")
            if old.get("config_hash") != config_hash(cfg):
                raise CrowdlensError(f"{path.parent} holds a run of another config; choose another --out")
            ledger.stages = {s["name"]: s for s in old.get("stages", [])}
        return ledger

    def record(self, task: Task, seconds: float) -> None:
        self.stages[task.name] = {"name": task.name, "seconds": round(seconds, 3), "command": task.command}
        self.save()

    def save(self) -> None:
        rank = {name: i for i, name in enumerate(self.order)}
        stages = sorted(self.stages.values(), key=lambda s: rank.get(s["name"], len(rank)))
        body = {
            "crowdlens_version": __version__,
            "config": to_dict(self.cfg),
            "config_hash": config_hash(self.cfg),
            "stages": stages,
            "commands": [s["command"] for s in stages],
            "total_seconds": round(sum(s["seconds"] for s in stages), 3),
            **self.extra,
        }
        atomic_write_bytes(self.path, (json.dumps(body, indent=2, sort_keys=True) + "\n").encode())


class Pipeline:
    """The stages of one run directory (see the module docstring)."""

    def __init__(self, cfg: PipelineConfig, out_dir: str | Path) -> None:
        self.cfg = cfg
        self.root = Path(out_dir)
        sim = cfg.dataset.sim
        self.data_path = self.root / "data" / f"{sim.scenario}{sim.n_humans}.mcap"
        self.cells = protocol_cells(cfg.protocol)
        self.seeds = [cfg.train.seed + i for i in range(cfg.training_seeds)]
        encoders = {c.encoder for c in self.cells if c.encoder}
        self.encoders = [e for e in ("sarl", "gcn") if e in encoders]
        self.ensemble_encoders = [e for e in self.encoders if any("ensemble" in c.method.needs and c.encoder == e for c in self.cells)]
        self.ldm_variants: dict[str, list[LDMVariant]] = {}
        """Encoder → the LDM variants its cells use (in :data:`LDM_VARIANTS` order)."""
        for enc in self.encoders:
            used = {c.ldm for c in self.cells if c.encoder == enc and c.ldm is not None}
            if used:
                self.ldm_variants[enc] = [v for v in LDM_VARIANTS if v in used]
        self.ldm_encoders = list(self.ldm_variants)
        self.table3_names = {c.name for c in table3_cells()}
        """Cells whose first seed records every step and latent (Table III)."""
        self.timed_names = {c.name for c in table_cells()}
        """Cells whose CT is timed: Tables I–II show it, and no other table does."""
        self._dataset: LoadedDataset | None = None

    # ---- paths
    def model(self, seed: int, name: str, kind: str) -> Path:
        """``models/s<seed>/<name>/<kind>.safetensors``."""
        return self.root / "models" / f"s{seed}" / name / f"{kind}.safetensors"

    @staticmethod
    def ldm_dir(encoder: str, variant: LDMVariant) -> str:
        """``<encoder>-ldm`` (the default LDM) or ``<encoder>-ldm-<variant>``."""
        return f"{encoder}-ldm" if variant == "default" else f"{encoder}-ldm-{variant}"

    def ldm_config(self, variant: LDMVariant) -> LDMConfig:
        return self.cfg.ldm if variant == "default" else self.cfg.paper_ldm

    def calibration_file(self, cell: Cell, seed: int) -> Path:
        """``models/s<seed>/calibration/<encoder>-<method>[-<ldm variant>].json``."""
        name = f"{cell.encoder}-{cell.method.name}" + (f"-{cell.ldm}" if cell.ldm is not None else "")
        return self.root / "models" / f"s{seed}" / "calibration" / f"{name}.json"

    def ensemble_seed(self, seed: int) -> int:
        """The first trained member seed of training seed ``seed``'s ensemble (members never share a seed)."""
        train = self.cfg.train
        trained = train.ensemble_members - (1 if self.cfg.ensemble_reuses_policy else 0)
        return train.ensemble_seed + (seed - train.seed) * trained

    def cell_dir(self, cell: Cell, seed: int) -> Path:
        """``eval/<cell>_s<seed>`` for a learned cell, ``eval/<cell>`` for a rule-based one."""
        return self.root / "eval" / (cell.name if cell.encoder is None else f"{cell.name}_s{seed}")

    def cell_paths(self, cell: Cell, seed: int) -> CheckpointPaths:
        """The checkpoints of a cell's method (the models its encoder was trained into with ``seed``)."""
        enc = cell.encoder
        needs = cell.method.needs
        return CheckpointPaths(
            policy=self.model(seed, f"{enc}", "policy") if "policy" in needs else None,
            ldm=self.model(seed, self.ldm_dir(f"{enc}", cell.ldm or "default"), "ldm") if "ldm" in needs else None,
            ensemble=self.model(seed, f"{enc}-ensemble", "ensemble") if "ensemble" in needs else None,
        )

    def dataset(self) -> LoadedDataset:
        if self._dataset is None:
            self._dataset = load_dataset([self.data_path])
        return self._dataset

    # ---- tasks
    def tasks(self) -> list[Task]:
        """Every task of the run, dependencies first."""
        cfg, data = self.cfg, self.data_path
        d = cfg.dataset
        generate_cmd = (
            f"crowdlens generate --scenario {d.sim.scenario} --humans {d.sim.n_humans} --episodes {d.episodes} "
            f"--seed {d.seed} --out {data}" + ("" if d.viz_topics else " --no-viz-topics")
        )
        tasks = [Task("generate", data, generate_cmd, GenerateJob(data, d))]
        for seed in self.seeds:
            tasks += self._training_tasks(seed)
        if "sarl" in self.encoders:
            out = self.root / "models" / "train_latents.parquet"
            first = self.seeds[0]
            sample = SampleLatentsJob(data, self.model(first, "sarl", "policy"), out, first)
            tasks.append(
                Task("sample training latents", out, "(part of crowdlens reproduce)", sample, deps=(f"train sarl policy s{first}",))
            )
        if cfg.detectors is not None and "sarl" in self.ldm_encoders:
            tasks += [self._detector_task(cfg.detectors, seed) for seed in self.seeds]
        calibrations = {self.calibration_file(c, self.seeds[0]).name: c for c in self.cells if c.calibrated}
        for seed in self.seeds:
            tasks += [self._calibrate_task(c, seed) for c in calibrations.values()]
        for cell in self.cells:
            tasks += [self._cell_task(cell, seed) for seed in (self.seeds if cell.encoder is not None else self.seeds[:1])]
        return tasks

    def _training_tasks(self, seed: int) -> list[Task]:
        """The trainings of one seed: policies, ensemble, flows and LDMs."""
        cfg, data = self.cfg, self.data_path
        cql_set, flow_set = set_args(cfg.cql, CQLConfig()), set_args(cfg.flow, FlowConfig())
        # A fixed thread count per training (1 unless set): the pipeline fills the cores with
        # parallel tasks instead, so no result depends on what else runs.
        cpus = cfg.train.threads or 1
        train = dataclasses.replace(cfg.train, threads=cpus)
        threads = f" --threads {cpus}"
        tag = f"s{seed}"
        tasks = []
        for enc in self.encoders:
            out = self.model(seed, enc, "policy")
            settings = dataclasses.replace(train, encoder=enc)
            command = f"crowdlens train policy --dataset {data} --encoder {enc} --seed {seed} --out {out.parent}{cql_set}{threads}"
            job = TrainJob("policy", (data,), out.parent, cfg.cql, settings, seed)
            tasks.append(Task(f"train {enc} policy {tag}", out, command, job, deps=("generate",), cpus=cpus))
        for enc in self.ensemble_encoders:
            out = self.model(seed, f"{enc}-ensemble", "ensemble")
            settings = dataclasses.replace(train, encoder=enc)
            first = self.ensemble_seed(seed)
            command = (
                f"crowdlens train ensemble --members {train.ensemble_members} --dataset {data} --encoder {enc} "
                f"--seed {first} --out {out.parent}{cql_set}{threads}"
            )
            policy: Path | None = None
            deps: tuple[str, ...] = ("generate",)
            if cfg.ensemble_reuses_policy:
                policy = self.model(seed, enc, "policy")
                command += f" --policy {policy}"
                deps += (f"train {enc} policy {tag}",)
            job = TrainJob("ensemble", (data,), out.parent, cfg.cql, settings, first, policy=policy)
            tasks.append(Task(f"train {enc} ensemble {tag}", out, command, job, deps=deps, cpus=cpus))
        for encoder, variants in self.ldm_variants.items():
            policy, flow = self.model(seed, encoder, "policy"), self.model(seed, f"{encoder}-flow", "flow")
            command = f"crowdlens train flow --policy {policy} --dataset {data} --seed {seed} --out {flow.parent}{flow_set}{threads}"
            job = TrainJob("flow", (data,), flow.parent, cfg.flow, train, seed, policy=policy)
            tasks.append(Task(f"train {encoder} flow {tag}", flow, command, job, deps=(f"train {encoder} policy {tag}",), cpus=cpus))
            for variant in variants:  # every LDM variant on the same flow
                ldm, ldm_cfg = self.model(seed, self.ldm_dir(encoder, variant), "ldm"), self.ldm_config(variant)
                command = (
                    f"crowdlens train ldm --policy {policy} --flow {flow} --dataset {data} --seed {seed} --out {ldm.parent}"
                    f"{set_args(ldm_cfg, LDMConfig())}{threads}"
                )
                job = TrainJob("ldm", (data,), ldm.parent, ldm_cfg, train, seed, policy=policy, flow=flow)
                tasks.append(Task(self._producer(ldm), ldm, command, job, deps=(f"train {encoder} flow {tag}",), cpus=cpus))
        return tasks

    def _detector_task(self, cfg: DetectorConfig, seed: int) -> Task:
        out = self.root / "detectors" / f"s{seed}"
        ldm_dirs = [self.ldm_dir("sarl", variant) for variant in self.ldm_variants["sarl"]]
        models = DetectorModels(
            policy=self.model(seed, "sarl", "policy"),
            ldms={name: self.model(seed, name, "ldm") for name in ldm_dirs},
            flows={"sarl-flow": self.model(seed, "sarl-flow", "flow")},
            ensemble=self.model(seed, "sarl-ensemble", "ensemble") if "sarl" in self.ensemble_encoders else None,
        )
        command = (
            f"crowdlens detectors --policy {models.policy}"
            + "".join(f" --ldm {path}" for path in models.ldms.values())
            + f" --flow {models.flows['sarl-flow']}"
            + (f" --ensemble {models.ensemble}" if models.ensemble else "")
            + f" --episodes {cfg.episodes} --seed {cfg.seed} --out {out}"
        )
        deps = tuple(
            self._producer(path) for path in (models.policy, *models.ldms.values(), *models.flows.values(), models.ensemble) if path
        )
        return Task(f"detectors s{seed}", out, command, DetectorJob(cfg, models, out, threads=1), deps=deps)

    def _calibrate_task(self, cell: Cell, seed: int) -> Task:
        """The calibration of ``cell``'s detector for one seed's models (shared by every cell of that detector)."""
        out = self.calibration_file(cell, seed)
        paths = self.cell_paths(cell, seed)
        method = type(cell.method)()  # the method's defaults; calibrate sets its threshold
        target = CalibrationTarget(kind="cr", value=self.cfg.target_cr)
        c, base = self.cfg.calibration, CalibrateConfig()
        command = f"crowdlens calibrate --method {method.name} --target-cr {target.value}"
        command += "".join(f" --{role} {getattr(paths, role)}" for role in method.needs)
        for name in ("episodes", "seed", "iterations", "state_episodes"):
            if getattr(c, name) != getattr(base, name):
                command += f" --{name.replace('_', '-')} {getattr(c, name)}"
        command += f" --out {out}"
        deps = tuple(self._producer(path) for path in (paths.policy, paths.ldm, paths.ensemble) if path is not None)
        return Task(f"calibrate {out.stem} s{seed}", out, command, CalibrateJob(method, paths, target, c, out), deps=deps)

    def _cell_task(self, cell: Cell, seed: int) -> Task:
        out = self.cell_dir(cell, seed)
        # Table III draws the first seed's episodes: only those record every step and latent.
        table3 = cell.name in self.table3_names and seed == self.seeds[0]
        # CT timed elsewhere would cost ~0.4 s of a 500-episode cell's ~3 s and appear in no table.
        timed = cell.name in self.timed_names
        base = self.cfg.eval
        cfg = dataclasses.replace(
            base,
            sim=dataclasses.replace(base.sim, scenario=cell.scenario, n_humans=cell.humans),
            record="all" if table3 else base.record,
            save_steps=table3 or base.save_steps,
            save_latents=table3 or base.save_latents,
            ct_samples=base.ct_samples if timed else 0,
        )
        paths = self.cell_paths(cell, seed)
        command = (
            f"crowdlens evaluate --method {cell.method.name} --scenario {cell.scenario} --humans {cell.humans} "
            f"--episodes {cfg.episodes} --seed {cfg.seed} --out {out}"
        )
        command += "".join(f" --{role} {getattr(paths, role)}" for role in cell.method.needs)
        deps = tuple(self._producer(path) for path in (paths.policy, paths.ldm, paths.ensemble) if path is not None)
        job: EvaluateJob | CalibratedEvaluateJob
        if cell.calibrated:
            calibration = self.calibration_file(cell, seed)
            command += f" --calibration {calibration}"
            deps += (f"calibrate {calibration.stem} s{seed}",)
            job = CalibratedEvaluateJob(cell.method.name, cfg, paths, calibration, out)
        else:
            if isinstance(cell.method, CQLLDM):
                command += f" --k {cell.method.k}"
            if isinstance(cell.method, CQLESMNE):
                command += f" --novelty-quantile {cell.method.novelty_quantile}"
            job = EvaluateJob(cell.method, cfg, paths, out)
        command += f" --record {cfg.record}" + (" --latents --steps" if table3 else "")
        if cfg.ct_samples != EvalConfig().ct_samples:
            command += f" --ct-samples {cfg.ct_samples}"
        return Task(f"evaluate {out.name}", out, command, job, deps=deps, cpus=cfg.threads)

    def _producer(self, model: Path) -> str:
        """The name of the task that writes a model file: ``models/s<seed>/<enc>[-<what>]/<kind>.safetensors``
        is made by ``train <enc> <what or kind> s<seed>`` (e.g. ``train sarl ldm-paper s0``)."""
        name, kind, seed = model.parent.name, model.stem, model.parent.parent.name
        encoder, _, what = name.partition("-")
        return f"train {encoder} {what or kind} {seed}"

    def novelty_thresholds(self) -> dict[str, dict[str, float]]:
        """The absolute ESM-NE thresholds of the protocol's quantiles, per training seed (``s<seed>``)."""
        out: dict[str, dict[str, float]] = {}
        for seed in self.seeds:
            for enc in self.ensemble_encoders:
                ensemble = load_ensemble(self.model(seed, f"{enc}-ensemble", "ensemble"))
                out.setdefault(f"s{seed}", {}).update({f"{q:.2f}": ensemble.novelty_threshold(q) for q in NOVELTY_QUANTILES})
        return out

    # ---- driver
    def run(
        self,
        *,
        on_event: Callable[[TaskEvent], None] | None = None,
        report: bool = True,
        discussion: str | None = None,
        workers: int | None = None,
        backend: Backend | None = None,
    ) -> Path:
        """Run every task not yet done; returns the report (or the run directory).

        Args:
            workers: cores to fill (None: ``backend.workers``, else every usable core, or a Ray cluster's CPUs).
            backend: where the tasks run (default: worker processes of this machine).
        """
        with owned_directory(self.root):
            return self._run(on_event=on_event, report=report, discussion=discussion, workers=workers, backend=backend or Backend())

    def _run(
        self,
        *,
        on_event: Callable[[TaskEvent], None] | None,
        report: bool,
        discussion: str | None,
        workers: int | None,
        backend: Backend,
    ) -> Path:
        # The code and machine at the start: the commit a run was made from, not one checked out while it ran.
        environment = {**environment_facts(), "training_threads": self.cfg.train.threads or 1}
        ledger = Ledger.open(self.root / "reproduce.json", self.cfg)  # first: a refused --out gains nothing
        (self.root / "eval").mkdir(exist_ok=True)
        remove_stale_staging(self.root / "eval")
        tasks = self.tasks()
        by_name = {t.name: t for t in tasks}
        ledger.order = [t.name for t in tasks]

        def recorded(event: TaskEvent) -> None:
            if event.kind == "finished":
                ledger.record(by_name[event.task.name], event.seconds)
            if on_event is not None:
                on_event(event)

        run_tasks(tasks, workers=workers or backend.workers, on_event=recorded, backend=backend.kind, address=backend.address)
        if self.ensemble_encoders:
            by_seed = self.novelty_thresholds()
            ledger.extra["novelty_thresholds_by_seed"] = by_seed
            ledger.extra["novelty_thresholds"] = by_seed[f"s{self.seeds[0]}"]
        ledger.extra["dataset"] = {"path": str(self.data_path), "sha256": self.dataset().inputs}
        ledger.extra["environment"] = environment
        models = self.root / "models"
        ledger.extra["models"] = {
            str(path.parent.relative_to(models)): {"path": str(path), "sha256": file_sha256(path)}
            for path in sorted(models.glob("s*/*/*.safetensors"))
        }
        ledger.save()
        if not report:
            return self.root
        start = time.perf_counter()
        readme = build_report(self.root, self.root / "report", cells=self.cells, discussion=discussion)
        ledger.stages["report"] = {
            "name": "report",
            "seconds": round(time.perf_counter() - start, 3),
            "command": f"crowdlens report {self.root} --out {self.root / 'report'}",
        }
        ledger.save()
        return readme
