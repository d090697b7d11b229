"""``crowdlens reproduce`` and ``crowdlens quickstart``: the whole method, stage by stage.

Stages: generate the ORCA dataset → train the SARL and GCN policies, the SARL ensemble, the
flows and the LDMs → sample training latents and calibrate the novelty thresholds →
evaluate every cell of the protocol → write the report. Every stage writes its output
atomically and is skipped when the output exists, so an interrupted run resumes where it
stopped (training itself resumes from its last checkpoint). ``reproduce.json`` records the
config, the equivalent command of each stage and the time it took.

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
from crowdlens.config import config_hash, to_dict
from crowdlens.data.generate import GenerateConfig, generate_dataset
from crowdlens.data.loader import LoadedDataset, load_dataset
from crowdlens.eval.controllers import ensemble_choice
from crowdlens.eval.metrics import write_parquet_atomic
from crowdlens.experiments.evaluate import Checkpoints, EvalConfig, RecordMode, evaluate
from crowdlens.experiments.protocol import NOVELTY_QUANTILES, Cell, paper_cells, table3_cells
from crowdlens.experiments.sweep import remove_interrupted
from crowdlens.provenance import CrowdlensError, atomic_write_bytes, file_sha256
from crowdlens.seeding import named_rng
from crowdlens.train.config import CQLConfig, FlowConfig, LDMConfig
from crowdlens.train.cql import dataset_latents, load_ensemble, load_policy, train_ensemble, train_policy
from crowdlens.train.features import transition_tensors
from crowdlens.train.flow import train_flow
from crowdlens.train.ldm import train_ldm
from crowdlens.viz.report import build_report

LATENT_SAMPLE = 2_000
"""Training states whose latents form the t-SNE background of Table III."""


@dataclass(frozen=True, kw_only=True, slots=True)
class PipelineConfig:
    """Everything ``reproduce`` / ``quickstart`` does, with the paper's defaults."""

    protocol: str = "paper"
    """``paper`` (every cell of Tables I–II, Figs. 3–5) or ``quickstart`` (Att-CQL, Att-CQL-LDM, Force)."""
    dataset: GenerateConfig = field(default_factory=GenerateConfig)
    """The demonstrations (paper: 500 ORCA episodes of 4-human circle crossing)."""
    cql: CQLConfig = field(default_factory=CQLConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    ldm: LDMConfig = field(default_factory=LDMConfig)
    train_seed: int = 0
    """Seed of the policies, flows and LDMs."""
    ensemble_seed: int = 100
    """Members use seeds ensemble_seed + 0..members − 1 (distinct from the main policy's)."""
    ensemble_members: int = 4
    eval_episodes: int = 500
    eval_seed: int = 100_000
    record: RecordMode = "failures"
    """Recordings per cell (the Table III cells always record every episode)."""
    threads: int = 2
    """torch threads for training."""

    def cells(self) -> list[Cell]:
        return protocol_cells(self.protocol)


def protocol_cells(protocol: str) -> list[Cell]:
    """The cells of a protocol: ``paper`` or ``quickstart``."""
    if protocol == "paper":
        return paper_cells()
    if protocol == "quickstart":
        return [*table3_cells(), Cell("force_circle4", "force", None, "circle", 4)]
    raise ValueError(f"unknown protocol {protocol!r}")


def run_cells(run_dir: Path) -> list[Cell] | None:
    """The cells a run directory was made for (from its ``reproduce.json``), or None if unknown."""
    ledger = run_dir / "reproduce.json"
    if not ledger.exists():
        return None
    try:
        return protocol_cells(json.loads(ledger.read_text())["config"]["protocol"])
    except (KeyError, ValueError, json.JSONDecodeError):
        return None


def quickstart_config(*, tiny: bool = False) -> PipelineConfig:
    """The quickstart: a small dataset and short training, ≤ 5 min on 2 cores (``tiny``: seconds, for tests)."""
    if tiny:
        return PipelineConfig(
            protocol="quickstart",
            dataset=dataclasses.replace(GenerateConfig(), episodes=12, viz_topics=False),
            cql=dataclasses.replace(CQLConfig(), n_steps=40, log_every=10, checkpoint_every=20, target_update_interval=10, batch_size=32),
            flow=dataclasses.replace(FlowConfig(), max_steps=20, eval_every=10, batch_size=64),
            ldm=dataclasses.replace(LDMConfig(), n_steps=40, warm_start_steps=10, log_every=10, checkpoint_every=20, batch_size=32),
            eval_episodes=6,
            record="all",
        )  # fmt: skip
    return PipelineConfig(
        protocol="quickstart",
        dataset=dataclasses.replace(GenerateConfig(), episodes=300),
        cql=dataclasses.replace(CQLConfig(), n_steps=4_000),
        flow=dataclasses.replace(FlowConfig(), max_steps=400),
        ldm=dataclasses.replace(LDMConfig(), n_steps=3_000, warm_start_steps=1_000),
        eval_episodes=200,
        record="all",
    )


# --------------------------------------------------------------------------- stages


@dataclass(frozen=True, slots=True)
class Stage:
    """One resumable step: done when ``output`` exists. ``run`` may return extra command arguments."""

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
        self.data_path = self.root / "data" / f"{cfg.dataset.sim.scenario}{cfg.dataset.sim.n_humans}.mcap"
        self.cells = cfg.cells()
        encoders = {c.encoder for c in self.cells if c.encoder}
        self.encoders = [e for e in ("sarl", "gcn") if e in encoders]
        self.needs_ensemble = any(c.method in ("cql-esm", "cql-esm-ne") for c in self.cells)
        self.ldm_encoders = [e for e in self.encoders if any(c.method == "cql-ldm" and c.encoder == e for c in self.cells)]
        self._dataset: LoadedDataset | None = None

    # ---- paths
    def model(self, name: str, kind: str) -> Path:
        return self.root / "models" / name / f"{kind}.safetensors"

    def dataset(self) -> LoadedDataset:
        if self._dataset is None:
            self._dataset = load_dataset([self.data_path])
        return self._dataset

    def _train_kwargs(self) -> dict[str, Any]:
        data = self.dataset()
        return {
            "dataset_hashes": data.inputs,
            "resume": True,
            "progress": False,
            "threads": self.cfg.threads,
        }

    # ---- stages
    def stages(self) -> list[Stage]:
        cfg, data = self.cfg, self.data_path
        d = cfg.dataset
        stages = [
            Stage(
                "generate",
                data,
                f"crowdlens generate --scenario {d.sim.scenario} --humans {d.sim.n_humans} --episodes {d.episodes} "
                f"--seed {d.seed} --out {data}" + ("" if d.viz_topics else " --no-viz-topics"),
                lambda: generate_dataset(data, d),
            )
        ]
        cql_set, flow_set, ldm_set = _set_args(cfg.cql, CQLConfig()), _set_args(cfg.flow, FlowConfig()), _set_args(cfg.ldm, LDMConfig())
        for enc in self.encoders:
            out = self.model(enc, "policy")
            stages.append(Stage(
                f"train {enc} policy", out,
                f"crowdlens train policy --dataset {data} --encoder {enc} --seed {cfg.train_seed} --out {out.parent}{cql_set}",
                lambda enc=enc, out=out: train_policy(self.dataset().transitions, cfg.cql, encoder=enc, seed=cfg.train_seed,  # type: ignore[misc]
                                                      out_dir=out.parent, **self._train_kwargs()),
            ))  # fmt: skip
        if self.needs_ensemble:
            out = self.model("sarl-ensemble", "ensemble")
            stages.append(Stage(
                "train sarl ensemble", out,
                f"crowdlens train ensemble --members {cfg.ensemble_members} --dataset {data} --encoder sarl "
                f"--seed {cfg.ensemble_seed} --out {out.parent}{cql_set}",
                lambda out=out: train_ensemble(self.dataset().transitions, cfg.cql, encoder="sarl", seed=cfg.ensemble_seed,  # type: ignore[misc]
                                               members=cfg.ensemble_members, out_dir=out.parent, workers=2, **self._train_kwargs()),
            ))  # fmt: skip
        for enc in self.ldm_encoders:
            policy, flow, ldm = self.model(enc, "policy"), self.model(f"{enc}-flow", "flow"), self.model(f"{enc}-ldm", "ldm")
            stages.append(Stage(
                f"train {enc} flow", flow,
                f"crowdlens train flow --policy {policy} --dataset {data} --seed {cfg.train_seed} --out {flow.parent}{flow_set}",
                lambda policy=policy, flow=flow: train_flow(policy, self.dataset().transitions, cfg.flow, seed=cfg.train_seed,  # type: ignore[misc]
                                                            out_dir=flow.parent, **self._train_kwargs()),
            ))  # fmt: skip
            stages.append(Stage(
                f"train {enc} ldm", ldm,
                f"crowdlens train ldm --policy {policy} --flow {flow} --dataset {data} --seed {cfg.train_seed} --out {ldm.parent}{ldm_set}",
                lambda policy=policy, flow=flow, ldm=ldm: train_ldm(policy, flow, self.dataset().transitions, cfg.ldm,  # type: ignore[misc]
                                                                    seed=cfg.train_seed, out_dir=ldm.parent, **self._train_kwargs()),
            ))  # fmt: skip
        if "sarl" in self.encoders:
            out = self.root / "models" / "sarl" / "train_latents.parquet"
            stages.append(Stage("sample training latents", out, "(part of crowdlens reproduce)", lambda out=out: self._sample_latents(out)))
        if self.needs_ensemble:
            out = self.root / "models" / "sarl-ensemble" / "novelty_thresholds.json"
            stages.append(Stage("calibrate novelty thresholds", out, "(part of crowdlens reproduce)", lambda out=out: self._novelty(out)))
        for cell in self.cells:
            stages.append(self._cell_stage(cell))
        return stages

    def _cell_stage(self, cell: Cell) -> Stage:
        out = self.root / "eval" / cell.name
        table3 = cell.name in {c.name for c in table3_cells()}
        sim = dataclasses.replace(self.cfg.dataset.sim, scenario=cell.scenario, n_humans=cell.humans)
        command = f"crowdlens evaluate --method {cell.method} --scenario {cell.scenario} --humans {cell.humans} " \
                  f"--episodes {self.cfg.eval_episodes} --seed {self.cfg.eval_seed} --out {out}"  # fmt: skip
        if cell.encoder:
            if cell.method in ("cql-esm", "cql-esm-ne"):
                command += f" --ensemble {self.model('sarl-ensemble', 'ensemble')}"
            else:
                command += f" --policy {self.model(cell.encoder, 'policy')}"
            if cell.method == "cql-ldm":
                command += f" --ldm {self.model(f'{cell.encoder}-ldm', 'ldm')} --k {cell.k}"
        command += f" --record {'all' if table3 else self.cfg.record}" + (" --latents --steps" if table3 else "")

        def run() -> str:
            novelty = None
            if cell.novelty_quantile is not None:
                novelty = self.novelty_thresholds()[f"{cell.novelty_quantile:.2f}"]
            cfg = EvalConfig(
                method=cell.method, sim=sim, episodes=self.cfg.eval_episodes, seed=self.cfg.eval_seed,
                k=cell.k if cell.k is not None else -0.5, novelty_threshold=novelty,
                record="all" if table3 else self.cfg.record, save_steps=table3, save_latents=table3,
            )  # fmt: skip
            paths = Checkpoints(
                policy=self.model(cell.encoder, "policy") if cell.method in ("cql", "cql-ldm") and cell.encoder else None,
                ldm=self.model(f"{cell.encoder}-ldm", "ldm") if cell.method == "cql-ldm" else None,
                ensemble=self.model("sarl-ensemble", "ensemble") if cell.method in ("cql-esm", "cql-esm-ne") else None,
            )
            evaluate(cfg, paths, out, k_given=cell.k is not None)
            return "" if novelty is None else f" --novelty {novelty:.6g}"

        return Stage(f"evaluate {cell.name}", out, command, run)

    def _sample_latents(self, out: Path) -> None:
        policy = load_policy(self.model("sarl", "policy"))
        data = transition_tensors(self.dataset().transitions, policy.config.gamma)
        rng = named_rng(self.cfg.train_seed, "tsne-latents")
        index = torch.from_numpy(np.sort(rng.choice(len(data), size=min(LATENT_SAMPLE, len(data)), replace=False)))
        latents = dataset_latents(policy.net, data.obs[index], data.mask[index]).numpy().astype(np.float32)
        frame = pl.DataFrame({"latent": pl.Series(latents).cast(pl.Array(pl.Float32, latents.shape[1]))})
        write_parquet_atomic(frame, out, {"crowdlens.policy_sha256": policy.checkpoint.sha256})

    def _novelty(self, out: Path) -> None:
        ensemble = load_ensemble(self.model("sarl-ensemble", "ensemble"))
        data = transition_tensors(self.dataset().transitions, ensemble.config.gamma)
        spreads = []
        with torch.inference_mode():
            for start in range(0, len(data), 4096):
                obs, mask = data.obs[start : start + 4096], data.mask[start : start + 4096]
                _, spread = ensemble_choice(torch.stack([m(obs, mask).q for m in ensemble.members]))
                spreads.append(spread)
        novelty = torch.cat(spreads).numpy()
        thresholds = {f"{q:.2f}": float(np.quantile(novelty, q)) for q in NOVELTY_QUANTILES}
        atomic_write_bytes(out, (json.dumps(thresholds, indent=2, sort_keys=True) + "\n").encode())

    def novelty_thresholds(self) -> dict[str, float]:
        path = self.root / "models" / "sarl-ensemble" / "novelty_thresholds.json"
        return {k: float(v) for k, v in json.loads(path.read_text()).items()}

    # ---- driver
    def run(self, *, on_stage: Callable[[str, int, int, bool], None] | None = None, report: bool = True,
            discussion: str | None = None) -> Path:  # fmt: skip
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
            extra_args = stage.run()
            if isinstance(extra_args, str):  # a cell learns its novelty threshold only when it runs
                stage = dataclasses.replace(stage, command=stage.command + extra_args)
            ledger.record(stage, time.perf_counter() - start)
        if self.needs_ensemble:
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
        ledger.stages["report"] = {"name": "report", "seconds": round(time.perf_counter() - start, 3),
                                   "command": f"crowdlens report {self.root} --out {self.root / 'report'}"}  # fmt: skip
        ledger.save()
        return readme


