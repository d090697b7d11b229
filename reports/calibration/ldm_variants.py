"""Compare LDM variants on calibration seeds (issue 11): ranking (AUROC/AP) and calibrated trade-off points.

For every training seed under ``--models`` (``s<seed>/sarl/policy.safetensors``, its
``s<seed>/sarl-ensemble/ensemble.safetensors`` if present, and one LDM per variant in
``s<seed>/<variant>/ldm.safetensors``; ``sarl-ldm`` is the paper's variant), this script

1. runs the detector benchmark (``crowdlens detectors``): vanilla CQL drives ``--episodes``
   calibration episodes, every LDM, the ensemble novelty and the geometric baselines score every
   decision, AUROC/AP against "a collision within H steps";
2. calibrates every (variant, run-time mode) pair — ``cql-ldm`` (the paper's switch) and
   ``cql-ldm-filter`` — for ``--target-cr`` by bisection (``crowdlens calibrate``), and the
   ensemble's ``cql-esm-ne`` the same way, and keeps the chosen point (SR, CR, RT, fallback
   share) and the whole curve.

Calibration episodes start at seed 200000 (disjoint from the dataset's 0… and the test seeds
100000…); the test seeds are never looked at here. The LDM variants are trained by
``crowdlens train ldm ... --set <field>=<value>`` (the commands are in ``reports/calibration/README.md``).

    python reports/calibration/ldm_variants.py --models /work/runs11/models --seeds 0,10 --out reports/calibration/ldm_variants.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from crowdlens.config import CalibrateConfig, DetectorConfig, SimConfig
from crowdlens.eval.calibration import CalibrationTarget
from crowdlens.eval.methods import CheckpointPaths, method_spec
from crowdlens.experiments.calibrate import calibrate
from crowdlens.experiments.detectors import DetectorModels, benchmark_detectors


def seed_models(root: Path, seed: int) -> tuple[Path, dict[str, Path], Path | None]:
    """The policy, the LDM variants (name → file) and the ensemble (or None) of one training seed."""
    base = root / f"s{seed}"
    ldms = {p.parent.name: p for p in sorted(base.glob("*/ldm.safetensors"))}
    ensemble = base / "sarl-ensemble" / "ensemble.safetensors"
    return base / "sarl" / "policy.safetensors", ldms, ensemble if ensemble.exists() else None


def format_tables(rows: list[dict[str, Any]], aurocs: list[dict[str, Any]]) -> str:
    """The trade-off table (one row per variant and mode, means over seeds) and the AUROC table, as Markdown."""
    lines = [
        "| variant | mode | CR | RT [s] (mean ± std) | SR | fallback share | per seed (seed, CR, RT) |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in sorted({(r["variant"], r["mode"]) for r in rows}):
        mine = [r for r in rows if (r["variant"], r["mode"]) == key]
        rts = [r["rt"] for r in mine]
        per_seed = [(r["seed"], round(r["cr"], 3), round(r["rt"], 2)) for r in mine]
        lines.append(
            f"| {key[0]} | {key[1]} | {statistics.mean(r['cr'] for r in mine):.3f} | {statistics.mean(rts):.2f} ± "
            f"{statistics.stdev(rts) if len(rts) > 1 else 0.0:.2f} | {statistics.mean(r['sr'] for r in mine):.3f} | "
            f"{statistics.mean(r['fallback_share'] for r in mine):.3f} | {per_seed} |"
        )
    auroc_lines = ["| detector | H | AUROC (mean over seeds) | AP | per seed |", "|---|---|---|---|---|"]
    for key in sorted({(a["detector"], a["horizon_steps"]) for a in aurocs}):
        mine = [a for a in aurocs if (a["detector"], a["horizon_steps"]) == key]
        auroc_lines.append(
            f"| {key[0]} | {key[1]} | {statistics.mean(a['auroc'] for a in mine):.3f} | {statistics.mean(a['ap'] for a in mine):.3f} | "
            f"{[round(a['auroc'], 3) for a in mine]} |"
        )
    return "\n".join(lines) + "\n\n" + "\n".join(auroc_lines) + "\n"


def merge(paths: list[Path], out: Path | None) -> None:
    """One pair of tables over several runs' JSON files (e.g. one per training seed)."""
    rows: list[dict[str, Any]] = []
    aurocs: list[dict[str, Any]] = []
    for path in paths:
        data = json.loads(path.read_text())
        rows += data["points"]
        aurocs += data["detectors"]
    # Two runs on one training seed score the baselines twice: keep one row per (seed, detector, H).
    aurocs = list({(a["seed"], a["detector"], a["horizon_steps"]): a for a in aurocs}.values())
    text = format_tables(rows, aurocs)
    sys.stdout.write(text)
    if out is not None:
        sources = ", ".join(p.name for p in paths)
        out.write_text(f"# LDM variants: calibration\n\nMerged from {sources}.\n\n{text}")
        out.with_suffix(".json").write_text(json.dumps({"points": rows, "detectors": aurocs}, indent=1) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=None)
    parser.add_argument("--merge", type=Path, nargs="+", default=None, help="merge these runs' JSON files instead of measuring")
    parser.add_argument("--seeds", default="0,10")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--humans", type=int, default=4)
    parser.add_argument("--target-cr", type=float, default=0.05)
    parser.add_argument("--variants", default=None, help="comma-separated LDM directory names (default: every one found)")
    parser.add_argument("--no-ensemble", action="store_true", help="skip ESM-NE")
    parser.add_argument("--out", type=Path, default=None, help="write the tables as Markdown here (and .json beside)")
    args = parser.parse_args()
    if args.merge:
        merge(args.merge, args.out)
        return
    if args.models is None:
        parser.error("--models is required unless --merge is given")
    sim = SimConfig(n_humans=args.humans)
    target = CalibrationTarget(kind="cr", value=args.target_cr)
    rows: list[dict[str, Any]] = []
    aurocs: list[dict[str, Any]] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        for seed in (int(s) for s in args.seeds.split(",")):
            policy, ldms, ensemble = seed_models(args.models, seed)
            if args.variants:
                ldms = {name: path for name, path in ldms.items() if name in args.variants.split(",")}
            if args.no_ensemble:
                ensemble = None
            bench = benchmark_detectors(
                DetectorConfig(sim=sim, episodes=args.episodes, bootstrap=200),
                DetectorModels(policy=policy, ldms=ldms, flows={}, ensemble=ensemble),
                Path(work) / f"detectors-s{seed}",
            )
            for row in bench.results.to_dicts():
                aurocs.append({"seed": seed, **row})
            cfg = CalibrateConfig(sim=sim, episodes=args.episodes)
            jobs: list[tuple[str, str, CheckpointPaths]] = [
                (variant, mode, CheckpointPaths(policy=policy, ldm=ldm))
                for variant, ldm in ldms.items()
                for mode in ("cql-ldm", "cql-ldm-filter")
            ]
            if ensemble is not None:
                jobs.append(("ensemble", "cql-esm-ne", CheckpointPaths(ensemble=ensemble)))
            for variant, mode, paths in jobs:
                result = calibrate(method_spec(mode), paths, target, cfg, Path(work) / f"{variant}-{mode}-s{seed}.json")
                point = next(p for p in result.points if p.threshold == result.threshold)
                rows.append(
                    {
                        "seed": seed,
                        "variant": variant,
                        "mode": mode,
                        "threshold": result.threshold,
                        "reached": result.reached,
                        "sr": point.sr,
                        "cr": point.cr,
                        "rt": point.rt,
                        "fallback_share": point.fallback_share,
                        "curve": [(p.threshold, p.cr, p.rt, p.fallback_share) for p in result.points],
                    }
                )
                sys.stderr.write(f"s{seed} {variant} {mode}: CR {point.cr:.3f} RT {point.rt:.2f} fallback {point.fallback_share:.3f}\n")
    tables = format_tables(rows, aurocs)
    summary = (
        f"Training seeds {args.seeds}, {args.episodes} calibration episodes (seeds 200000…) of the {args.humans}-human circle crossing, "
        f"target CR ≤ {args.target_cr}; {time.perf_counter() - start:.0f} s."
    )
    text = f"{summary}\n\n{tables}"
    sys.stdout.write(text)
    if args.out is not None:
        args.out.write_text(f"# LDM variants: calibration\n\n{text}\nCommand: `python {' '.join(sys.argv)}`\n")
        args.out.with_suffix(".json").write_text(json.dumps({"points": rows, "detectors": aurocs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
