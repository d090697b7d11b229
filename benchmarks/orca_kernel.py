"""Micro-benchmark of ``crowdlens.sim.orca.orca_velocities`` (µs per call).

Usage::

    python benchmarks/orca_kernel.py [--json] [--batches 1,256] [--agents 6]

Reports the first call in this process (numba compile, or cache load when the on-disk
cache is warm) and the steady-state time per call for each batch size, on random
circle-crossing-like crowds (agents walking toward random goals in an 8 m square).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numba
import numpy as np

from crowdlens.sim.orca import orca_velocities


def _crowd(rng: np.random.Generator, batch: int, agents: int) -> tuple[np.ndarray, ...]:
    pos = rng.uniform(-4.0, 4.0, (batch, agents, 2))
    goals = rng.uniform(-4.0, 4.0, (batch, agents, 2))
    to_goal = goals - pos
    pref = to_goal / np.maximum(np.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-9)
    vel = pref * rng.uniform(0.0, 1.0, (batch, agents, 1))
    return pos, vel, np.full((batch, agents), 0.31), pref, np.ones((batch, agents))


def _time_per_call(args: tuple[np.ndarray, ...], min_seconds: float = 0.5) -> float:
    """Best-of-5 mean time per call (s), each round running for about min_seconds / 5."""
    n = 1
    while True:  # calibrate the number of calls per round
        t0 = time.perf_counter()
        for _ in range(n):
            orca_velocities(*args)
        if time.perf_counter() - t0 > min_seconds / 5:
            break
        n *= 2
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            orca_velocities(*args)
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", default="1,256", help="comma-separated batch sizes")
    parser.add_argument("--agents", default="6", help="comma-separated agents per episode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print a JSON list of records")
    opts = parser.parse_args()
    batches = [int(b) for b in opts.batches.split(",")]
    agents = [int(a) for a in opts.agents.split(",")]

    rng = np.random.default_rng(opts.seed)
    t0 = time.perf_counter()
    orca_velocities(*_crowd(rng, 1, agents[0]))
    first_call_s = time.perf_counter() - t0

    records = []
    for a in agents:
        for b in batches:
            per_call = _time_per_call(_crowd(rng, b, a))
            records.append(
                {
                    "batch": b,
                    "agents": a,
                    "us_per_call": per_call * 1e6,
                    "us_per_agent": per_call * 1e6 / (b * a),
                    "first_call_s": first_call_s,
                    "numba": numba.__version__,
                    "numpy": np.__version__,
                    "python": platform.python_version(),
                }
            )
    if opts.json:
        print(json.dumps(records, indent=2))
        return
    print(f"first call (compile, or cache load when warm): {first_call_s * 1e3:.1f} ms")
    print(f"{'batch':>6} {'agents':>6} {'µs/call':>10} {'µs/agent':>9}")
    for r in records:
        print(f"{r['batch']:6d} {r['agents']:6d} {r['us_per_call']:10.2f} {r['us_per_agent']:9.3f}")


if __name__ == "__main__":
    main()
