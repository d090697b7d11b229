"""Wall time of the bad-input and fault suite (issue 14: ≤ 90 s in CI).

    python benchmarks/fault_suite.py [--rounds 2] [--json]

Runs ``python -m pytest -m fault`` (the ``fault`` marker of ``tests/conftest.py``) in a fresh
interpreter per round and reports each round's wall time, the test counts and the 1-minute load
average before it: another job on the machine invalidates the figure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAR_S = 90.0


def one_round() -> dict[str, object]:
    load = os.getloadavg()[0]
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-m", "fault", "-p", "no:cacheprovider"], cwd=ROOT, capture_output=True, text=True
    )
    wall = time.perf_counter() - start
    last = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    counts = {kind: int(n) for n, kind in re.findall(r"(\d+) (passed|failed|error|skipped)", last)}
    return {"wall_s": round(wall, 1), "exit_code": proc.returncode, "load_before": round(load, 2), **counts}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rounds = [one_round() for _ in range(args.rounds)]
    met = all(r["exit_code"] == 0 and float(str(r["wall_s"])) <= BAR_S for r in rounds)
    report = {"bar_s": BAR_S, "rounds": rounds, "met": met}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    for r in rounds:
        print(f"fault suite: {r['wall_s']} s wall, {r.get('passed', 0)} passed, exit {r['exit_code']}, load before {r['load_before']}")
    print(f"bar ≤ {BAR_S:g} s: {'met' if met else 'not met'}")


if __name__ == "__main__":
    main()
