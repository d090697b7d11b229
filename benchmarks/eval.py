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


class RunModels:
    """The policy, LDM and calibrations of the first training seed of a run directory."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.policy = root / SEED_MODELS / "sarl" / "policy.safetensors"
        self.ldm = root / SEED_MODELS / "sarl-ldm" / "ldm.safetensors"

    def calibration(self, method: str) -> Path | None:
        if method not in ("cql-ldm", "cql-ldm-filter"):
            return None
        calibrated = cell(method_spec(method), "sarl", "circle", 4, calibrated=True)
        path = Pipeline(quickstart_config(), self.root).calibration_file(calibrated, seed=0)
        return path if path.is_file() else None


class Shipped:
    """The models and calibrations inside the package."""

    def __init__(self) -> None:
        self.manifest = shipped_models()
        self.root = Path("shipped")
        self.policy, self.ldm = self.manifest.path("policy"), self.manifest.path("ldm")

    def calibration(self, method: str) -> Path | None:
        return self.manifest.calibration(method) if method in ("cql-ldm", "cql-ldm-filter") else None


def models(run: str, scratch: Path) -> RunModels | Shipped:
    if run == "shipped":
        return Shipped()
    found = RunModels(Path(run))
    if found.ldm.exists():
        return found
    tiny = RunModels(scratch / "tiny")
    Pipeline(quickstart_config(tiny=True), tiny.root).run(report=False)
    return tiny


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
            spec, calibration = method_spec(method), found.calibration(method)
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
                    "mean_steps": round(float(episodes["steps"].cast(pl.Float64).mean() or 0.0), 1),
                    "kib_per_recording": round(size / 1024 / args.episodes, 1),
                    "models": str(found.root if found.root != scratch / "tiny" else "tiny pipeline"),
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
