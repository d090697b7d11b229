"""Simulator throughput: env steps per second with the ORCA robot, circle crossing.

A batched step of B episodes counts B env steps. Each measurement runs full episodes
(resets included, like CrowdNav's figures) until at least ``--min-steps`` env steps are done.

    python benchmarks/sim.py [--json] [--batches 1,256] [--humans 4,5,6,8,10]

Reference (CrowdNav + Python-RVO2, same 2-core CPU, robot visible): 5,669 steps/s with 5
humans, 1,331 with 10 (shared/reference/crowdnav.md §9.1).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from crowdlens.config import SimConfig
from crowdlens.sim.policies import OrcaExpert
from crowdlens.sim.rollout import policy_controller, run_batch

CROWDNAV_STEPS_PER_S = {5: 5669, 10: 1331}


def measure(batch: int, humans: int, min_steps: int) -> float:
    cfg = SimConfig(scenario="circle", n_humans=humans)
    controller = policy_controller(OrcaExpert(dt=cfg.dt, orca=cfg.orca), quantize=False)
    run_batch(cfg, controller, np.arange(batch))  # warm-up (numba compile / cache load)
    steps, seed = 0, 10_000
    start = time.perf_counter()
    while steps < min_steps:
        records = run_batch(cfg, controller, np.arange(seed, seed + batch))
        steps += sum(r.length for r in records)
        seed += batch
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print a JSON list of records")
    parser.add_argument("--batches", default="1,256")
    parser.add_argument("--humans", default="4,5,6,8,10")
    parser.add_argument("--min-steps", type=int, default=40_000)
    args = parser.parse_args()
    records = []
    for batch in [int(b) for b in args.batches.split(",")]:
        for humans in [int(n) for n in args.humans.split(",")]:
            min_steps = args.min_steps if batch > 1 else args.min_steps // 8
            records.append({"batch": batch, "humans": humans, "steps_per_s": round(measure(batch, humans, min_steps), 1)})
    if args.json:
        print(json.dumps(records))
        return
    print(f"{'batch':>6} {'humans':>6} {'steps/s':>12} {'vs CrowdNav':>12}")
    for rec in records:
        ref = CROWDNAV_STEPS_PER_S.get(rec["humans"])
        ratio = f"{rec['steps_per_s'] / ref:.1f}x" if ref else "-"
        print(f"{rec['batch']:>6} {rec['humans']:>6} {rec['steps_per_s']:>12,.0f} {ratio:>12}")


if __name__ == "__main__":
    main()
