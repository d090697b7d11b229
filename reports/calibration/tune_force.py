"""Choose the social-force fallback's settings on calibration seeds (issue 10): a grid, measured.

Every setting drives the force policy alone over ``--episodes`` calibration episodes (seeds from
200000, disjoint from the dataset's 0… and the test seeds 100000…) of circle crossing with 4, 6
and 8 humans, the paper's environment (``SimConfig()``). A setting *qualifies* when, on these
seeds, it is safer than the targets with a margin — CR ≤ half the target at every crowd size
(targets 0.5 / 2 / 4 %), RT ≤ the paper's force RT (18.40 / 19.93 / 21.18 s) and SR ≥ 0.97 at 4
humans — and the chosen one is the qualifying setting with the lowest summed CR (ties: lowest
summed RT). The test seeds are never looked at here.

    python reports/calibration/tune_force.py --episodes 1000 --out reports/calibration/force_grid.md
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import itertools
import json
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

from crowdlens.config import CALIBRATION_SEED, SimConfig, SocialForceParams
from crowdlens.eval.methods import Force, Models
from crowdlens.eval.metrics import RunKeys, episodes_frame, summarize
from crowdlens.eval.runner import run_method
from crowdlens.seeding import episode_seeds

CROWDS = (4, 6, 8)
CR_TARGET = {4: 0.005, 6: 0.02, 8: 0.04}
RT_PAPER = {4: 18.40, 6: 19.93, 8: 21.18}


def measure(params: SocialForceParams, episodes: int) -> dict[str, Any]:
    row: dict[str, Any] = {**dataclasses.asdict(params)}
    for n in CROWDS:
        sim = SimConfig(n_humans=n)
        method = Force(social_force=params)
        result = run_method(sim, method.name, method.controller(Models(), sim), episode_seeds(CALIBRATION_SEED, episodes), ct_samples=0)
        frame = episodes_frame(result.episodes, RunKeys(run_id="tune", method=method.name, encoder=None, scenario="circle", humans=n))
        s = summarize(frame).row(0, named=True)
        row[f"sr{n}"], row[f"cr{n}"], row[f"rt{n}"] = s["success_rate"], s["collision_rate"], s["nav_time_s"]
    row["qualifies"] = (
        all(row[f"cr{n}"] <= CR_TARGET[n] / 2 for n in CROWDS)
        and all(row[f"rt{n}"] is not None and row[f"rt{n}"] <= RT_PAPER[n] for n in CROWDS)
        and row["sr4"] >= 0.97
    )
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--grid", type=json.loads, default=None, help="JSON {field: [values]} (default: the built-in grid)")
    parser.add_argument("--out", type=Path, default=None, help="write the table as Markdown here (and .json beside)")
    args = parser.parse_args()
    grid = args.grid or {
        "lookahead": [1.5, 2.0, 2.5, 3.0],
        "clearance": [0.0, 0.05, 0.1],
        "speed_fraction": [0.6, 0.7, 0.8],
    }
    base = SocialForceParams()
    settings = [dataclasses.replace(base, **dict(zip(grid, values, strict=True))) for values in itertools.product(*grid.values())]
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        rows = list(pool.map(measure, settings, [args.episodes] * len(settings)))
    rows.sort(key=lambda r: (not r["qualifies"], sum(r[f"cr{n}"] for n in CROWDS), sum(r[f"rt{n}"] or 99 for n in CROWDS)))
    keys = list(grid)
    header = "| " + " | ".join(keys) + " | SR4 | CR4 | CR6 | CR8 | RT4 | RT6 | RT8 | qualifies |"
    lines = [header, "|" + "---|" * (len(keys) + 8)]
    for r in rows:
        cells = [str(r[k]) for k in keys] + [f"{r['sr4']:.3f}"] + [f"{r[f'cr{n}']:.3f}" for n in CROWDS]
        cells += [f"{r[f'rt{n}']:.2f}" if r[f"rt{n}"] is not None else "-" for n in CROWDS] + ["yes" if r["qualifies"] else "no"]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    chosen = rows[0]
    summary = (
        f"{len(rows)} settings × {len(CROWDS)} crowd sizes × {args.episodes} calibration episodes (seeds {CALIBRATION_SEED}…) "
        f"in {time.perf_counter() - start:.0f} s; chosen: " + ", ".join(f"{k}={chosen[k]}" for k in keys)
    )
    sys.stdout.write(summary + "\n\n" + table + "\n")
    if args.out is not None:
        args.out.write_text(
            f"# Social-force fallback: calibration grid\n\n{summary}\n\nCommand: `python {' '.join(sys.argv)}`\n\n{table}\n"
        )
        args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
