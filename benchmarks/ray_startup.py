"""Ray's fixed cost per run on this machine: start-up, cold workers and shutdown of the instance a run starts (issue 12).

    python benchmarks/ray_startup.py [--rounds 3] [--json]

Each round starts a 2-CPU instance exactly as ``--backend ray`` without ``--address`` does
(``RayExecutor``: ``ray.init`` with the backend's arguments), runs two tasks at once that import
what an evaluation cell imports (the cold start of both workers), and stops the instance. It
reports the wall time of each phase, the CPU time the whole machine spent during ``ray.init``
(``/proc/stat``, both cores), and the CPU time of each Ray process measured after the start
(``/proc/<pid>/stat``): how much of the start-up is work that overlapping cannot hide. Linux only.

These are the seconds a sweep on a Ray instance it starts pays on top of ``--workers 2``; the
sweep bar (``sweep.py``: ≤ 0.6× of ``--workers 1``) leaves Ray 0.6 × (``--workers 1``) −
(``--workers 2``) of them on the 12-cell detector grid (benchmarks/README.md has the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from crowdlens.experiments.ray_backend import RayExecutor
from crowdlens.experiments.tasks import Task

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class ImportEvaluation:
    """A task's job: import what an evaluation cell needs (a cold worker's first cost)."""

    def __call__(self) -> None:
        import crowdlens.eval.methods  # noqa: F401
        import crowdlens.experiments.evaluate  # noqa: F401


def machine_cpu_s() -> float:
    """CPU seconds every core of this machine has spent busy since boot (user, nice, system, irq, softirq, steal)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle, iowait = fields[3], fields[4]
    return (sum(fields) - idle - iowait) * TICK_S


def ray_processes_cpu_s() -> dict[str, float]:
    """CPU seconds of each running Ray process other than this one, by a short name."""
    cpu: dict[str, float] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if "ray" not in command:
            continue
        words = command.split() or ["?"]
        script = next((Path(w).name for w in words if w.endswith(".py")), Path(words[0]).name)
        cpu[f"{script} ({entry.name})"] = (int(stat[11]) + int(stat[12])) * TICK_S  # utime + stime
    return cpu


def one_round() -> dict[str, object]:
    """Start an instance, run two cold tasks, stop it; the phases' seconds."""
    start = time.perf_counter()
    cpu_before = machine_cpu_s()
    with RayExecutor(address=None, workers=2, short_tasks=True) as executor:
        started = time.perf_counter()
        start_cpu = machine_cpu_s() - cpu_before
        processes = ray_processes_cpu_s()
        futures = [executor.submit(Task(f"import {k}", Path("unused"), "", ImportEvaluation()), 1) for k in range(2)]
        for future in futures:
            future.result()
        stopping = time.perf_counter()
    stopped = time.perf_counter()
    return {
        "start_s": round(started - start, 2),
        "start_cpu_s": round(start_cpu, 2),
        "first_two_tasks_s": round(stopping - started, 2),
        "shutdown_s": round(stopped - stopping, 2),
        "ray_process_cpu_s": {name: round(v, 2) for name, v in sorted(processes.items(), key=lambda kv: -kv[1])},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    rounds = [one_round() for _ in range(args.rounds)]
    report: dict[str, object] = {"rounds": rounds}
    for key in ("start_s", "start_cpu_s", "first_two_tasks_s", "shutdown_s"):
        values = [float(r[key]) for r in rounds]  # type: ignore[arg-type]
        report[key] = {"median": round(statistics.median(values), 2), "min": min(values), "max": max(values)}
    if args.json:
        print(json.dumps(report))
        return
    for key in ("start_s", "start_cpu_s", "first_two_tasks_s", "shutdown_s"):
        figure = report[key]
        print(f"{key:18s} median {figure['median']:5.2f}  range {figure['min']:.2f}–{figure['max']:.2f}")  # type: ignore[index]
    print("CPU of Ray's processes after the start (last round):")
    for name, seconds in rounds[-1]["ray_process_cpu_s"].items():  # type: ignore[attr-defined]
        print(f"  {seconds:5.2f} s  {name}")


if __name__ == "__main__":
    main()
