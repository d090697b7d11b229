"""Evaluation throughput and decision latency (CT).

    python benchmarks/eval.py [--run shipped|RUN_DIR] [--episodes 500] [--seed 100000] [--json]

Measures, on 4-human circle crossing:

* wall time of ``crowdlens evaluate --method cql-ldm --episodes 500`` with every episode
  recorded (bar: ≤ 30 s), split into model loading, batched rollout, CT timing, recordings
  and tables;
* CT, the latency of one decision for one state at batch 1, mean and p95 over the run's
  sampled states, for cql-ldm (bar ≤ 1.0 ms; paper 1.8 ms; issue 11 asks ≤ 0.6 ms of the
  default detector, filter included), cql-ldm-filter, cql (≤ 0.7 ms; paper 1.3 ms) and force
  (≤ 0.1 ms; paper 0.2 ms). The LDM methods run at the calibrated threshold of their models
  when there is one, else at the spec's default k.

The models are the shipped ones by default (``--run shipped``: issue 11's bars are stated on
them, with their shipped calibrations), or a quickstart or reproduce run directory's first
training seed (``models/s0/``, its ``calibration/``); a directory without them gets a
seconds-long tiny pipeline trained first (its near-random policy makes long episodes, a
pessimistic case for the rollout time).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from crowdlens.config import EvalConfig, SimConfig, default, quickstart_config
from crowdlens.eval.methods import CheckpointPaths, method_spec
from crowdlens.experiments.calibrate import apply_calibration, read_calibration
from crowdlens.experiments.evaluate import evaluate
from crowdlens.experiments.pipeline import Pipeline
from crowdlens.protocol.cells import cell
from crowdlens.shipped import shipped_models

SEED_MODELS = Path("models") / "s0"
"""The first training seed's models in a quickstart or reproduce run directory."""

CALIBRATED = ("cql-ldm", "cql-ldm-filter")
"""The methods measured at a calibrated threshold when the models come with one."""


@dataclass(frozen=True, slots=True)
class BenchModels:
    """The policy and LDM a benchmark evaluates, and the calibration file of each calibrated method."""

    label: str
    policy: Path
    ldm: Path
    calibrations: dict[str, Path]


def shipped() -> BenchModels:
    manifest = shipped_models()
    policy, ldm = manifest.path("policy"), manifest.path("ldm")
    assert policy is not None and ldm is not None, "the package ships a policy and an LDM"
    calibrations = {m: path for m in CALIBRATED if (path := manifest.calibration(m)) is not None}
    return BenchModels("shipped", policy, ldm, calibrations)


def run_models(root: Path, label: str) -> BenchModels:
    """The first training seed of a run directory, with the calibration files it has."""
    pipeline = Pipeline(quickstart_config(), root)
    files = {m: pipeline.calibration_file(cell(method_spec(m), "sarl", "circle", 4, calibrated=True), seed=0) for m in CALIBRATED}
    return BenchModels(
        label,
        root / SEED_MODELS / "sarl" / "policy.safetensors",
        root / SEED_MODELS / "sarl-ldm" / "ldm.safetensors",
        {m: path for m, path in files.items() if path.is_file()},
    )


def models(run: str, scratch: Path) -> BenchModels:
    if run == "shipped":
        return shipped()
    found = run_models(Path(run), run)
    if found.ldm.exists():
        return found
    Pipeline(quickstart_config(tiny=True), scratch / "tiny").run(report=False)
    return run_models(scratch / "tiny", "tiny pipeline")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="shipped", help="shipped, or a quickstart / reproduce run directory")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=default(EvalConfig, "seed"), help="root seed of the test episodes")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        found = models(args.run, scratch)
        policy, ldm = found.policy, found.ldm
        results = []
        for method, paths in (
            ("cql-ldm", CheckpointPaths(policy=policy, ldm=ldm)),
            ("cql-ldm-filter", CheckpointPaths(policy=policy, ldm=ldm)),
            ("cql", CheckpointPaths(policy=policy)),
            ("force", CheckpointPaths()),
        ):
            cfg = EvalConfig(sim=SimConfig(n_humans=4), episodes=args.episodes, seed=args.seed, record="all")
            spec, calibration = method_spec(method), found.calibrations.get(method)
            if calibration is not None:  # the default detector: the run's calibrated threshold
                spec = apply_calibration(read_calibration(calibration), method, paths)
            start = time.perf_counter()
            outcome = evaluate(spec, cfg, paths, scratch / f"eval-{method}", calibration=calibration)
            wall = time.perf_counter() - start
            summary = outcome.summary.row(0, named=True)
            episodes = pl.read_parquet(scratch / f"eval-{method}" / "episodes.parquet")
            size = sum(p.stat().st_size for p in (scratch / f"eval-{method}" / "recordings").glob("*.rrd"))
            results.append(
                {
                    "method": method,
                    "episodes": args.episodes,
                    "wall_s": round(wall, 2),
                    **{k: round(v, 2) for k, v in outcome.timings.items()},
                    "ct_mean_ms": round(summary["decision_ms"], 3),
                    "ct_p95_ms": round(summary["decision_ms_p95"], 3),
                    "mean_steps": round(float(episodes["steps"].to_numpy().mean()), 1),
                    "kib_per_recording": round(size / 1024 / args.episodes, 1),
                    "models": found.label,
                    "seed": args.seed,
                    "threshold": "calibrated" if calibration is not None else "spec default",
                }
            )
    if args.json:
        print(json.dumps(results))
        return
    for r in results:
        print(
            f"{r['method']:14s} {r['episodes']} episodes in {r['wall_s']:6.2f} s wall "
            f"(load {r['load_s']:.2f}, rollout {r['rollout_s']:.2f}, CT timing {r['ct_timing_s']:.2f}, "
            f"recordings {r['recordings_s']:.2f}, tables {r['tables_s']:.2f}); mean {r['mean_steps']} steps; "
            f"CT {r['ct_mean_ms']:.3f} ms (p95 {r['ct_p95_ms']:.3f}); {r['kib_per_recording']} KiB/recording; "
            f"threshold: {r['threshold']}"
        )
    print(f"models: {results[0]['models']}")


if __name__ == "__main__":
    main()
