"""Choose Att-CQL's hyperparameters on calibration seeds (issue 10): settings × training seeds, measured.

Every setting (a set of ``CQLConfig`` overrides) trains the SARL policy on the paper's dataset
(500 ORCA demonstrations of 4-human circle crossing, seed 0) with each of ``--seeds`` training
seeds — calibration training seeds, not the ones ``reproduce`` reports (0, 1, 2) — and drives
``--episodes`` calibration episodes (seeds from 200000, disjoint from the dataset's 0… and the
test seeds 100000…) of the paper's environment. The chosen setting has the highest mean success
rate over the training seeds (ties: the lowest mean collision rate). The test seeds are never
looked at here.

    python reports/calibration/tune_cql.py --out reports/calibration/cql_grid.md
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from crowdlens.config import CALIBRATION_SEED, CQLConfig, GenerateConfig, SimConfig
from crowdlens.data.generate import generate_dataset
from crowdlens.data.loader import load_dataset
from crowdlens.eval.methods import CQL, Models
from crowdlens.eval.metrics import RunKeys, episodes_frame, summarize
from crowdlens.eval.runner import run_method
from crowdlens.seeding import episode_seeds
from crowdlens.train.artifacts import load_policy
from crowdlens.train.cql import train_policy

SETTINGS: list[dict[str, Any]] = [
    {},
    {"alpha": 0.3},
    {"alpha": 1.0},
    {"alpha": 0.3, "n_steps": 20_000},
]
"""The overrides tried: the current defaults, then the levers of issue 10 one at a time."""


def measure(job: tuple[dict[str, Any], int, str, int, str]) -> dict[str, Any]:
    """Train one (setting, seed) and evaluate it on the calibration episodes."""
    overrides, seed, data_path, episodes, work = job
    torch.set_num_threads(1)  # two jobs share the two cores
    cfg = dataclasses.replace(CQLConfig(), **overrides)
    dataset = load_dataset([data_path])
    out = Path(work) / f"{json.dumps(overrides, sort_keys=True)}-s{seed}".replace(" ", "").replace('"', "")
    start = time.perf_counter()
    train_policy(dataset.transitions, cfg, encoder="sarl", seed=seed, out_dir=out, dataset_hashes=dataset.inputs, progress=False, threads=1)
    train_s = time.perf_counter() - start
    models = Models(policy=load_policy(out / "policy.safetensors"))
    sim = SimConfig()
    method = CQL()
    result = run_method(sim, method.name, method.controller(models, sim), episode_seeds(CALIBRATION_SEED, episodes), ct_samples=0)
    frame = episodes_frame(result.episodes, RunKeys(run_id="tune", method=method.name, encoder="sarl", scenario="circle", humans=4))
    row = summarize(frame).row(0, named=True)
    return {
        "setting": overrides,
        "seed": seed,
        "sr": row["success_rate"],
        "cr": row["collision_rate"],
        "rt": row["nav_time_s"],
        "train_s": round(train_s, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seeds", default="10,11,12", help="calibration training seeds (not reproduce's 0, 1, 2)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--settings", type=json.loads, default=None, help="JSON list of CQLConfig overrides (default: built in)")
    parser.add_argument("--out", type=Path, default=None, help="write the table as Markdown here (and .json beside)")
    args = parser.parse_args()
    settings = args.settings if args.settings is not None else SETTINGS
    seeds = [int(s) for s in args.seeds.split(",")]
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        data_path = Path(work) / "circle4.mcap"
        generate_dataset(data_path, GenerateConfig())
        jobs = [(setting, seed, str(data_path), args.episodes, work) for setting in settings for seed in seeds]
        with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            runs = list(pool.map(measure, jobs))
    rows = []
    for setting in settings:
        mine = [r for r in runs if r["setting"] == setting]
        sr, cr = [r["sr"] for r in mine], [r["cr"] for r in mine]
        rts = [r["rt"] for r in mine if r["rt"] is not None]
        rows.append(
            {
                "setting": setting,
                "sr_mean": statistics.mean(sr),
                "sr_std": statistics.stdev(sr) if len(sr) > 1 else 0.0,
                "cr_mean": statistics.mean(cr),
                "cr_std": statistics.stdev(cr) if len(cr) > 1 else 0.0,
                "rt_mean": statistics.mean(rts) if rts else None,
                "per_seed": [(r["seed"], round(r["sr"], 3), round(r["cr"], 3)) for r in mine],
                "train_s": statistics.mean(r["train_s"] for r in mine),
            }
        )
    rows.sort(key=lambda r: (-r["sr_mean"], r["cr_mean"]))
    lines = [
        "| setting | SR (mean ± std) | CR (mean ± std) | RT [s] | per seed (seed, SR, CR) | training [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        label = ", ".join(f"{k}={v}" for k, v in r["setting"].items()) or "defaults"
        rt = f"{r['rt_mean']:.2f}" if r["rt_mean"] is not None else "-"
        lines.append(
            f"| {label} | {r['sr_mean']:.3f} ± {r['sr_std']:.3f} | {r['cr_mean']:.3f} ± {r['cr_std']:.3f} | {rt} | "
            f"{r['per_seed']} | {r['train_s']:.0f} |"
        )
    table = "\n".join(lines)
    chosen = ", ".join(f"{k}={v}" for k, v in rows[0]["setting"].items()) or "the defaults"
    summary = (
        f"{len(settings)} settings × training seeds {seeds} × {args.episodes} calibration episodes (seeds {CALIBRATION_SEED}…, "
        f"4-human circle crossing) in {time.perf_counter() - start:.0f} s; chosen (highest mean SR): {chosen}"
    )
    sys.stdout.write(summary + "\n\n" + table + "\n")
    if args.out is not None:
        args.out.write_text(f"# Att-CQL: calibration grid\n\n{summary}\n\nCommand: `python {' '.join(sys.argv)}`\n\n{table}\n")
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
