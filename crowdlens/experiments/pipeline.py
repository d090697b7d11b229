"""``crowdlens reproduce`` and ``crowdlens quickstart``: the whole method, stage by stage.

Tasks: generate the ORCA dataset → train the SARL and GCN policies, the SARL ensemble, the
flows and the LDMs → sample training latents → evaluate every cell of the protocol → write the
report. Every task writes its output atomically and is skipped when the output exists, so an
interrupted run resumes where it stopped (training itself resumes from its last checkpoint).
Tasks run in worker processes, as many at a time as there are cores, each with its fixed
thread count (``crowdlens.experiments.tasks``). ``reproduce.json`` records the config, the
equivalent command of each task and its wall time.

Layout of ``<out>``::

    data/circle4.mcap
    models/{sarl,gcn}/policy.safetensors, models/sarl-ensemble/ensemble.safetensors,
    models/{sarl,gcn}-flow/flow.safetensors, models/{sarl,gcn}-ldm/ldm.safetensors,
    models/sarl/train_latents.parquet
    eval/<cell>/...            (one ``crowdlens evaluate`` run directory per protocol cell)
    report/README.md + PNGs    (``crowdlens report``)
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
    CQLConfig,
    EvalConfig,
    FlowConfig,
    GenerateConfig,
    LDMConfig,
    PipelineConfig,
    TrainSettings,
    config_hash,
    to_dict,
)
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import LoadedDataset, load_dataset
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQLESMNE, CQLLDM, CheckpointPaths, MethodSpec
from crowdlens.eval.metrics import write_parquet_atomic
from crowdlens.experiments.evaluate import evaluate
from crowdlens.experiments.sweep import remove_interrupted
from crowdlens.experiments.tasks import Task, TaskEvent, run_tasks
from crowdlens.protocol.cells import NOVELTY_QUANTILES, Cell, protocol_cells, table3_cells
from crowdlens.provenance import atomic_write_bytes, file_sha256
from crowdlens.report.build import build_report
from crowdlens.seeding import named_rng
from crowdlens.train.artifacts import load_ensemble, load_policy
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.features import dataset_latents, transition_tensors
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm
from crowdlens.train.resources import usable_cores

LATENT_SAMPLE = 2_000
"""Training states whose latents form the t-SNE background of Table III."""


def run_cells(run_dir: Path) -> list[Cell] | None:
    """The cells a run directory was made for (from its ``reproduce.json``), or None if unknown."""
    ledger = run_dir / "reproduce.json"
    if not ledger.exists():
        return None
    try:
        return protocol_cells(json.loads(ledger.read_text())["config"]["protocol"])
    except (KeyError, ValueError, CrowdlensError, json.JSONDecodeError):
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
class TrainJob:
    """One training of the pipeline: ``policy``, ``ensemble``, ``flow`` or ``ldm`` (resumable)."""

    kind: str
    data: Path
    out_dir: Path
    cfg: CQLConfig | FlowConfig | LDMConfig
    settings: TrainSettings
    seed: int
    policy: Path | None = None
    flow: Path | None = None

    def __call__(self) -> None:
        dataset = load_dataset([self.data])
        kw: dict[str, Any] = {
            "dataset_hashes": dataset.inputs,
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
            train_ensemble(dataset.transitions, self.cfg, encoder=self.settings.encoder, members=self.settings.ensemble_members, **kw)
        elif self.kind == "flow":
            assert isinstance(self.cfg, FlowConfig) and self.policy is not None
            train_flow(self.policy, dataset.transitions, self.cfg, **kw)
        elif self.kind == "ldm":
            assert isinstance(self.cfg, LDMConfig) and self.policy is not None and self.flow is not None
            train_ldm(self.policy, self.flow, dataset.transitions, self.cfg, **kw)
        else:
            raise ValueError(f"unknown training {self.kind!r}")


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
class EvaluateJob:
    """``crowdlens evaluate``: one cell."""

    method: MethodSpec
    cfg: EvalConfig
    paths: CheckpointPaths
    out: Path

    def __call__(self) -> None:
        evaluate(self.method, self.cfg, self.paths, self.out)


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
            old = json.loads(path.read_text())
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


def _set_args(cfg: Any, base: Any) -> str:
    """``--set field=value`` for every field that differs from the defaults."""
    parts = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if value != getattr(base, f.name):
            text = ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
            parts.append(f"--set {f.name}={text}")
    return (" " + " ".join(parts)) if parts else ""


class Pipeline:
    """The stages of one run directory (see the module docstring)."""

    def __init__(self, cfg: PipelineConfig, out_dir: str | Path) -> None:
        self.cfg = cfg
        self.root = Path(out_dir)
        sim = cfg.dataset.sim
        self.data_path = self.root / "data" / f"{sim.scenario}{sim.n_humans}.mcap"
        self.cells = protocol_cells(cfg.protocol)
        encoders = {c.encoder for c in self.cells if c.encoder}
        self.encoders = [e for e in ("sarl", "gcn") if e in encoders]
        self.ensemble_encoders = [e for e in self.encoders if any("ensemble" in c.method.needs and c.encoder == e for c in self.cells)]
        self.ldm_encoders = [e for e in self.encoders if any("ldm" in c.method.needs and c.encoder == e for c in self.cells)]
        self._dataset: LoadedDataset | None = None

    # ---- paths
    def model(self, name: str, kind: str) -> Path:
        return self.root / "models" / name / f"{kind}.safetensors"

    def cell_paths(self, cell: Cell) -> CheckpointPaths:
        """The checkpoints of a cell's method (the models its encoder was trained into)."""
        enc = cell.encoder
        needs = cell.method.needs
        return CheckpointPaths(
            policy=self.model(f"{enc}", "policy") if "policy" in needs else None,
            ldm=self.model(f"{enc}-ldm", "ldm") if "ldm" in needs else None,
            ensemble=self.model(f"{enc}-ensemble", "ensemble") if "ensemble" in needs else None,
        )

    def dataset(self) -> LoadedDataset:
        if self._dataset is None:
            self._dataset = load_dataset([self.data_path])
        return self._dataset

    # ---- tasks
    def tasks(self) -> list[Task]:
        """Every task of the run, dependencies first."""
        cfg, data = self.cfg, self.data_path
        d, train = cfg.dataset, cfg.train
        generate_cmd = (
            f"crowdlens generate --scenario {d.sim.scenario} --humans {d.sim.n_humans} --episodes {d.episodes} "
            f"--seed {d.seed} --out {data}" + ("" if d.viz_topics else " --no-viz-topics")
        )
        tasks = [Task("generate", data, generate_cmd, GenerateJob(data, d))]
        cql_set, flow_set, ldm_set = _set_args(cfg.cql, CQLConfig()), _set_args(cfg.flow, FlowConfig()), _set_args(cfg.ldm, LDMConfig())
        # A fixed thread count per training (1 unless set): the pipeline fills the cores with
        # parallel tasks instead, so no result depends on what else runs.
        cpus = train.threads or 1
        train = dataclasses.replace(train, threads=cpus)
        threads = f" --threads {cpus}"
        for enc in self.encoders:
            out = self.model(enc, "policy")
            settings = dataclasses.replace(train, encoder=enc)
            command = f"crowdlens train policy --dataset {data} --encoder {enc} --seed {train.seed} --out {out.parent}{cql_set}{threads}"
            job = TrainJob("policy", data, out.parent, cfg.cql, settings, train.seed)
            tasks.append(Task(f"train {enc} policy", out, command, job, deps=("generate",), cpus=cpus))
        for enc in self.ensemble_encoders:
            out = self.model(f"{enc}-ensemble", "ensemble")
            settings = dataclasses.replace(train, encoder=enc)
            command = (
                f"crowdlens train ensemble --members {train.ensemble_members} --dataset {data} --encoder {enc} "
                f"--seed {train.ensemble_seed} --out {out.parent}{cql_set}{threads}"
            )
            job = TrainJob("ensemble", data, out.parent, cfg.cql, settings, train.ensemble_seed)
            tasks.append(Task(f"train {enc} ensemble", out, command, job, deps=("generate",), cpus=cpus))
        for enc in self.ldm_encoders:
            policy, flow, ldm = self.model(enc, "policy"), self.model(f"{enc}-flow", "flow"), self.model(f"{enc}-ldm", "ldm")
            command = f"crowdlens train flow --policy {policy} --dataset {data} --seed {train.seed} --out {flow.parent}{flow_set}{threads}"
            job = TrainJob("flow", data, flow.parent, cfg.flow, train, train.seed, policy=policy)
            tasks.append(Task(f"train {enc} flow", flow, command, job, deps=(f"train {enc} policy",), cpus=cpus))
            command = (
                f"crowdlens train ldm --policy {policy} --flow {flow} --dataset {data} --seed {train.seed} "
                f"--out {ldm.parent}{ldm_set}{threads}"
            )
            job = TrainJob("ldm", data, ldm.parent, cfg.ldm, train, train.seed, policy=policy, flow=flow)
            tasks.append(Task(f"train {enc} ldm", ldm, command, job, deps=(f"train {enc} flow",), cpus=cpus))
        if "sarl" in self.encoders:
            out = self.root / "models" / "sarl" / "train_latents.parquet"
            sample = SampleLatentsJob(data, self.model("sarl", "policy"), out, train.seed)
            tasks.append(Task("sample training latents", out, "(part of crowdlens reproduce)", sample, deps=("train sarl policy",)))
        tasks += [self._cell_task(cell) for cell in self.cells]
        return tasks

    def _cell_task(self, cell: Cell) -> Task:
        out = self.root / "eval" / cell.name
        table3 = cell.name in {c.name for c in table3_cells()}
        base = self.cfg.eval
        cfg = dataclasses.replace(
            base,
            sim=dataclasses.replace(base.sim, scenario=cell.scenario, n_humans=cell.humans),
            record="all" if table3 else base.record,
            save_steps=table3 or base.save_steps,
            save_latents=table3 or base.save_latents,
        )
        paths = self.cell_paths(cell)
        command = (
            f"crowdlens evaluate --method {cell.method.name} --scenario {cell.scenario} --humans {cell.humans} "
            f"--episodes {cfg.episodes} --seed {cfg.seed} --out {out}"
        )
        command += "".join(f" --{role} {getattr(paths, role)}" for role in cell.method.needs)
        if isinstance(cell.method, CQLLDM):
            command += f" --k {cell.method.k}"
        if isinstance(cell.method, CQLESMNE):
            command += f" --novelty-quantile {cell.method.novelty_quantile}"
        command += f" --record {cfg.record}" + (" --latents --steps" if table3 else "")
        deps = tuple(self._producer(path) for path in (paths.policy, paths.ldm, paths.ensemble) if path is not None)
        return Task(f"evaluate {cell.name}", out, command, EvaluateJob(cell.method, cfg, paths, out), deps=deps, cpus=cfg.threads)

    def _producer(self, model: Path) -> str:
        """The name of the task that writes a model file."""
        name, kind = model.parent.name, model.stem  # models/<enc>[-flow|-ldm|-ensemble]/<kind>.safetensors
        encoder = name.split("-")[0]
        return f"train {encoder} {kind}"

    def novelty_thresholds(self) -> dict[str, float]:
        """The absolute ESM-NE thresholds of the protocol's quantiles, per ensemble encoder."""
        out = {}
        for enc in self.ensemble_encoders:
            ensemble = load_ensemble(self.model(f"{enc}-ensemble", "ensemble"))
            out.update({f"{q:.2f}": ensemble.novelty_threshold(q) for q in NOVELTY_QUANTILES})
        return out

    # ---- driver
    def run(
        self,
        *,
        on_event: Callable[[TaskEvent], None] | None = None,
        report: bool = True,
        discussion: str | None = None,
        workers: int | None = None,
    ) -> Path:
        """Run every task not yet done on ``workers`` cores (None: all usable); returns the report (or the run directory)."""
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "eval").mkdir(exist_ok=True)
        remove_interrupted(self.root / "eval")
        ledger = Ledger.open(self.root / "reproduce.json", self.cfg)
        tasks = self.tasks()
        by_name = {t.name: t for t in tasks}
        ledger.order = [t.name for t in tasks]

        def recorded(event: TaskEvent) -> None:
            if event.kind == "finished":
                ledger.record(by_name[event.task.name], event.seconds)
            if on_event is not None:
                on_event(event)

        run_tasks(tasks, workers=workers or usable_cores(), on_event=recorded)
        if self.ensemble_encoders:
            ledger.extra["novelty_thresholds"] = self.novelty_thresholds()
        ledger.extra["dataset"] = {"path": str(self.data_path), "sha256": self.dataset().inputs}
        ledger.extra["models"] = {
            path.parent.name: {"path": str(path), "sha256": file_sha256(path)}
            for path in sorted((self.root / "models").glob("*/*.safetensors"))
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
