"""``crowdlens reproduce`` and ``crowdlens quickstart``: the whole method, stage by stage.

Stages: generate the ORCA dataset → train the SARL and GCN policies, the SARL ensemble, the
flows and the LDMs → sample training latents → evaluate every cell of the protocol → write the
report. Every stage writes its output atomically and is skipped when the output exists, so an
interrupted run resumes where it stopped (training itself resumes from its last checkpoint).
``reproduce.json`` records the config, the equivalent command of each stage and its time.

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
from crowdlens.config import CQLConfig, FlowConfig, LDMConfig, PipelineConfig, config_hash, to_dict
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import LoadedDataset, load_dataset
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQLESMNE, CQLLDM, CheckpointPaths
from crowdlens.eval.metrics import write_parquet_atomic
from crowdlens.experiments.evaluate import evaluate
from crowdlens.experiments.sweep import remove_interrupted
from crowdlens.protocol.cells import NOVELTY_QUANTILES, Cell, protocol_cells, table3_cells
from crowdlens.provenance import atomic_write_bytes, file_sha256
from crowdlens.report.build import build_report
from crowdlens.seeding import named_rng
from crowdlens.train.artifacts import load_ensemble, load_policy
from crowdlens.train.cql import train_ensemble, train_policy
from crowdlens.train.features import dataset_latents, transition_tensors
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm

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


# --------------------------------------------------------------------------- stages


@dataclass(frozen=True, slots=True)
class Stage:
    """One resumable step: done when ``output`` exists."""

    name: str
    output: Path
    command: str
    run: Callable[[], Any]


@dataclass
class Ledger:
    """``reproduce.json``: the config, the commands and the time of every stage (rewritten after each)."""

    path: Path
    cfg: PipelineConfig
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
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

    def record(self, stage: Stage, seconds: float) -> None:
        self.stages[stage.name] = {"name": stage.name, "seconds": round(seconds, 3), "command": stage.command}
        self.save()

    def save(self) -> None:
        body = {
            "crowdlens_version": __version__,
            "config": to_dict(self.cfg),
            "config_hash": config_hash(self.cfg),
            "stages": list(self.stages.values()),
            "commands": [s["command"] for s in self.stages.values()],
            "total_seconds": round(sum(s["seconds"] for s in self.stages.values()), 3),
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

    def _train_kwargs(self) -> dict[str, Any]:
        return {"dataset_hashes": self.dataset().inputs, "resume": True, "progress": False, "threads": self.cfg.train.threads}

    # ---- stages
    def stages(self) -> list[Stage]:
        cfg, data = self.cfg, self.data_path
        d, train = cfg.dataset, cfg.train
        generate_cmd = (
            f"crowdlens generate --scenario {d.sim.scenario} --humans {d.sim.n_humans} --episodes {d.episodes} "
            f"--seed {d.seed} --out {data}" + ("" if d.viz_topics else " --no-viz-topics")
        )
        stages = [Stage("generate", data, generate_cmd, lambda: generate_dataset(data, d))]
        cql_set, flow_set, ldm_set = _set_args(cfg.cql, CQLConfig()), _set_args(cfg.flow, FlowConfig()), _set_args(cfg.ldm, LDMConfig())
        for enc in self.encoders:
            out = self.model(enc, "policy")
            command = f"crowdlens train policy --dataset {data} --encoder {enc} --seed {train.seed} --out {out.parent}{cql_set}"
            run = lambda enc=enc, out=out: train_policy(  # noqa: E731
                self.dataset().transitions, cfg.cql, encoder=enc, seed=train.seed, out_dir=out.parent, **self._train_kwargs()
            )
            stages.append(Stage(f"train {enc} policy", out, command, run))
        for enc in self.ensemble_encoders:
            out = self.model(f"{enc}-ensemble", "ensemble")
            command = (
                f"crowdlens train ensemble --members {train.ensemble_members} --dataset {data} --encoder {enc} "
                f"--seed {train.ensemble_seed} --out {out.parent}{cql_set}"
            )
            run = lambda enc=enc, out=out: train_ensemble(  # noqa: E731
                self.dataset().transitions,
                cfg.cql,
                encoder=enc,
                seed=train.ensemble_seed,
                members=train.ensemble_members,
                out_dir=out.parent,
                **self._train_kwargs(),
            )
            stages.append(Stage(f"train {enc} ensemble", out, command, run))
        for enc in self.ldm_encoders:
            policy, flow, ldm = self.model(enc, "policy"), self.model(f"{enc}-flow", "flow"), self.model(f"{enc}-ldm", "ldm")
            command = f"crowdlens train flow --policy {policy} --dataset {data} --seed {train.seed} --out {flow.parent}{flow_set}"
            run = lambda policy=policy, flow=flow: train_flow(  # noqa: E731
                policy, self.dataset().transitions, cfg.flow, seed=train.seed, out_dir=flow.parent, **self._train_kwargs()
            )
            stages.append(Stage(f"train {enc} flow", flow, command, run))
            command = (
                f"crowdlens train ldm --policy {policy} --flow {flow} --dataset {data} --seed {train.seed} --out {ldm.parent}{ldm_set}"
            )
            run = lambda policy=policy, flow=flow, ldm=ldm: train_ldm(  # noqa: E731
                policy, flow, self.dataset().transitions, cfg.ldm, seed=train.seed, out_dir=ldm.parent, **self._train_kwargs()
            )
            stages.append(Stage(f"train {enc} ldm", ldm, command, run))
        if "sarl" in self.encoders:
            out = self.root / "models" / "sarl" / "train_latents.parquet"
            stages.append(Stage("sample training latents", out, "(part of crowdlens reproduce)", lambda out=out: self._sample_latents(out)))
        stages += [self._cell_stage(cell) for cell in self.cells]
        return stages

    def _cell_stage(self, cell: Cell) -> Stage:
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
        return Stage(f"evaluate {cell.name}", out, command, lambda: evaluate(cell.method, cfg, paths, out))

    def _sample_latents(self, out: Path) -> None:
        policy = load_policy(self.model("sarl", "policy"))
        data = transition_tensors(self.dataset().transitions, policy.config.gamma)
        rng = named_rng(self.cfg.train.seed, "tsne-latents")
        index = torch.from_numpy(np.sort(rng.choice(len(data), size=min(LATENT_SAMPLE, len(data)), replace=False)))
        latents = dataset_latents(policy.net, data.obs[index], data.mask[index]).numpy().astype(np.float32)
        frame = pl.DataFrame({"latent": pl.Series(latents).cast(pl.Array(pl.Float32, latents.shape[1]))})
        write_parquet_atomic(frame, out, {"crowdlens.policy_sha256": policy.checkpoint.sha256})

    def novelty_thresholds(self) -> dict[str, float]:
        """The absolute ESM-NE thresholds of the protocol's quantiles, per ensemble encoder."""
        out = {}
        for enc in self.ensemble_encoders:
            ensemble = load_ensemble(self.model(f"{enc}-ensemble", "ensemble"))
            out.update({f"{q:.2f}": ensemble.novelty_threshold(q) for q in NOVELTY_QUANTILES})
        return out

    # ---- driver
    def run(
        self, *, on_stage: Callable[[str, int, int, bool], None] | None = None, report: bool = True, discussion: str | None = None
    ) -> Path:
        """Run every stage not yet done; returns the report (or the run directory)."""
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "eval").mkdir(exist_ok=True)
        remove_interrupted(self.root / "eval")
        ledger = Ledger.open(self.root / "reproduce.json", self.cfg)
        stages = self.stages()
        for index, stage in enumerate(stages):
            skipped = stage.output.exists()
            if on_stage is not None:
                on_stage(stage.name, index, len(stages), skipped)
            if skipped:
                continue
            start = time.perf_counter()
            stage.run()
            ledger.record(stage, time.perf_counter() - start)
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
