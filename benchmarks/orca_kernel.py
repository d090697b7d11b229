"""Micro-benchmark of ``crowdlens.sim.orca.orca_velocities`` (µs per call).

Usage::

    python benchmarks/orca_kernel.py [--batches 1 256] [--agents 6] [--json]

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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 256])
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    opts = parser.parse_args()

    rng = np.random.default_rng(opts.seed)
    t0 = time.perf_counter()
    orca_velocities(*_crowd(rng, 1, opts.agents))
    first_call_s = time.perf_counter() - t0

    rows = []
    for b in opts.batches:
        per_call = _time_per_call(_crowd(rng, b, opts.agents))
        rows.append({"batch": b, "agents": opts.agents, "us_per_call": per_call * 1e6,
                     "us_per_agent": per_call * 1e6 / (b * opts.agents)})  # fmt: skip
    result = {
        "first_call_s": first_call_s,
        "numba": numba.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "rows": rows,
    }
    if opts.json:
        print(json.dumps(result, indent=2))
        return
    print(f"first call (compile or cache load): {first_call_s * 1e3:.1f} ms")
    for r in rows:
        print(f"B={r['batch']:5d} A={r['agents']}: {r['us_per_call']:9.2f} µs/call  ({r['us_per_agent']:.3f} µs/agent)")


if __name__ == "__main__":
    main()
