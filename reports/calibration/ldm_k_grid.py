"""The spacing of the default LDM's k grid (``DEFAULT_LDM_K``), measured on calibration seeds (issue 11).

The protocol draws the default LDM's safety-efficiency curve (gate ``cql-ldm`` and filter
``cql-ldm-filter``, δ = m + kσ) at 4, 6 and 8 humans from a fixed k grid. This script evaluates
both modes at every k of a fine grid and the force policy, for every training seed of a
``crowdlens reproduce`` run (``<run>/models/s<seed>/sarl`` and ``sarl-ldm``), on calibration
episodes (seed 200000, disjoint from the dataset's 0… and the test seeds 100000…; the test seeds
are never looked at here). For each crowd size it reports the curve (means over the seeds) and,
for every candidate grid, the lowest RT the grid reaches with CR at most Force's CR + 1 point and
how far that is below Force's RT.

    python reports/calibration/ldm_k_grid.py --run runs/paper --out reports/calibration/ldm_k_grid.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

from crowdlens.config import Backend, EvalConfig
from crowdlens.config.eval import CALIBRATION_SEED
from crowdlens.eval.methods import CQLLDM, CheckpointPaths, CQLLDMFilter, Force
from crowdlens.experiments.summary import summary_by_run
from crowdlens.experiments.sweep import grid, run_sweep
from crowdlens.protocol.cells import HUMAN_COUNTS as HUMANS
from crowdlens.provenance import atomic_write_bytes
from crowdlens.report.tradeoff import FORCE_CR_MARGIN

FINE_K = (0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25)
CANDIDATE_GRIDS = {"0.5 steps (1.0, 1.5, 2.0)": (1.0, 1.5, 2.0), "0.25 steps (1.0 … 2.0)": (1.0, 1.25, 1.5, 1.75, 2.0)}


def seed_paths(run: Path, seed: int) -> CheckpointPaths:
    """The SARL policy and default LDM of one training seed of a reproduce run."""
    models = run / "models" / f"s{seed}"
    return CheckpointPaths(policy=models / "sarl" / "policy.safetensors", ldm=models / "sarl-ldm" / "ldm.safetensors")


def evaluate_seed(paths: CheckpointPaths, seed: int, episodes: int, out: Path) -> list[dict[str, Any]]:
    """Summary rows of the fine grid and Force for one training seed's models."""
    methods = [spec(k=k) for spec in (CQLLDM, CQLLDMFilter) for k in FINE_K] + [Force()]
    cells = grid(EvalConfig(episodes=episodes, seed=CALIBRATION_SEED, record="none"), methods=methods, scenarios=["circle"], humans=HUMANS)
    run_sweep(cells, paths, out, backend=Backend(workers=2))
    table, _ = summary_by_run(out)
    return [dict(row, training_seed=seed) for row in table.to_dicts()]


def mean_rt(rows: list[dict[str, Any]]) -> float | None:
    """Mean RT over the seeds that had a successful episode (None if none had)."""
    times = [r["nav_time_s"] for r in rows if r["nav_time_s"] is not None]
    return statistics.mean(times) if times else None


def curve_tables(rows: list[dict[str, Any]]) -> str:
    """Per crowd size: the curve (means over training seeds) and each candidate grid's margin over Force."""
    mean = statistics.mean
    parts = []
    for humans in HUMANS:
        force = [r for r in rows if r["method"] == "force" and r["humans"] == humans]
        force_cr, force_rt = mean(r["collision_rate"] for r in force), mean_rt(force)
        level = force_cr + FORCE_CR_MARGIN
        lines = [
            f"### {humans} humans: Force CR {force_cr:.3f}, RT {'—' if force_rt is None else f'{force_rt:.2f}'} s; level CR ≤ {level:.3f}",
            "",
            "| mode | k | CR (mean; per seed) | RT [s] | fallback share |",
            "|---|---:|---|---:|---:|",
        ]
        margins = []
        for method in ("cql-ldm", "cql-ldm-filter"):
            points = {}
            for k in FINE_K:
                mine = [r for r in rows if r["method"] == method and r["humans"] == humans and r["k"] == k]
                cr, rt = mean(r["collision_rate"] for r in mine), mean_rt(mine)
                points[k] = (cr, rt)
                per_seed = ", ".join(f"{r['collision_rate']:.3f}" for r in mine)
                rt_text = "—" if rt is None else f"{rt:.2f}"
                lines.append(f"| {method} | {k:+.2f} | {cr:.3f} ({per_seed}) | {rt_text} | {mean(r['fallback_share'] for r in mine):.2f} |")
            for name, ks in CANDIDATE_GRIDS.items():
                within = [rt for k in ks for cr, rt in [points[k]] if rt is not None and cr <= level + 1e-9]
                best = min(within) if within else None
                margin = "—" if best is None or force_rt is None else f"{best:.2f} s, {force_rt - best:.2f} s below Force"
                margins.append(f"- {method}, grid {name}: lowest RT at CR ≤ {level:.3f}: {margin}")
        parts.append("\n".join([*lines, "", *margins]))
    return "\n\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a crowdlens reproduce run directory")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds (models/s<seed>)")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--out", type=Path, required=True, help="Markdown file; the rows go beside it as .json")
    args = parser.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    paths = {seed: seed_paths(args.run, seed) for seed in seeds}
    missing = [str(path) for p in paths.values() for path in (p.policy, p.ldm) if path is None or not path.is_file()]
    if missing:
        parser.error(f"{missing[0]} does not exist: --run must be a `crowdlens reproduce` run with models for every --seeds entry")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            rows += evaluate_seed(paths[seed], seed, args.episodes, Path(tmp) / f"s{seed}")
    header = (
        "# The default LDM's k grid: calibration\n\n"
        f"Training seeds {', '.join(map(str, seeds))} of `{args.run}`; {args.episodes} circle-crossing episodes per cell from "
        f"seed {CALIBRATION_SEED}. Made by `python reports/calibration/ldm_k_grid.py --run {args.run} --seeds {args.seeds} "
        f"--episodes {args.episodes} --out {args.out}`.\n\n"
    )
    atomic_write_bytes(args.out, (header + curve_tables(rows) + "\n").encode())
    atomic_write_bytes(args.out.with_suffix(".json"), (json.dumps(rows, indent=1, default=str) + "\n").encode())


if __name__ == "__main__":
    main()
