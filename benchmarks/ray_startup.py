"""Ray's fixed cost per run on this machine: start-up, cold workers and shutdown of the instance a run starts (issue 12).

    python benchmarks/ray_startup.py [--rounds 3] [--address auto] [--json]

Each round starts a 2-CPU instance exactly as ``--backend ray`` without ``--address`` does
(``RayExecutor``: ``ray.init`` with the backend's arguments), runs two tasks at once that import
what a learned method's evaluation cell imports (the cold start of both workers), and stops the
instance. It reports the wall time of each phase, the CPU time the whole machine spent during ``ray.init``
(``/proc/stat``, both cores), and the CPU time of each Ray process measured after the start
(``/proc/<pid>/stat``): how much of the start-up is work that overlapping cannot hide. Linux only.

``--address auto`` joins a running instance instead (``ray start --head --num-cpus 2``, left to
settle first), as ``--backend ray --address auto`` does: the start is then the connection, the
shutdown the disconnection, and the helpers' CPU (spent since ``ray start``) is not reported.

Every round runs in a fresh Python process, as every sweep does: a process that has been
connected once joins a running instance again in 0.04 s instead of 0.5–1 s, which no real run
would see.

These are the seconds a sweep on a Ray instance it starts pays on top of ``--workers 2``; the
sweep bar (``sweep.py``: ≤ 0.6× of ``--workers 1``) leaves Ray 0.6 × (``--workers 1``) −
(``--workers 2``) of them on the 12-cell detector grid (benchmarks/README.md has the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdlens.errors import CrowdlensError
from crowdlens.experiments.ray_backend import RayExecutor
from crowdlens.experiments.tasks import Task

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
PHASES = ("start_s", "start_cpu_s", "first_two_tasks_s", "shutdown_s")
"""The seconds each round reports, summarized over the rounds."""


@dataclass(frozen=True)
class ImportEvaluation:
    """A task's job: import what a learned method's evaluation cell needs (a cold worker's first cost).

    The checkpoint loaders are imported too: ``crowdlens.eval.methods`` defers them (and with them
    torch and nflows) to the first controller it builds, which every learned cell does.
    """

    def __call__(self) -> None:
        import crowdlens.eval.methods  # noqa: F401
        import crowdlens.experiments.evaluate  # noqa: F401
        import crowdlens.train.artifacts  # noqa: F401


def machine_cpu_s() -> float:
    """CPU seconds every core of this machine has spent busy since boot (user, nice, system, irq, softirq, steal)."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle, iowait = fields[3], fields[4]
    return (sum(fields) - idle - iowait) * TICK_S


def ray_processes_cpu_s() -> dict[str, float]:
    """CPU seconds of each running Ray process other than this round and the benchmark that started it, by a short name."""
    cpu: dict[str, float] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in (os.getpid(), os.getppid()):  # this round and the benchmark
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


def one_round(address: str | None) -> dict[str, object]:
    """Start an instance (or join the one at ``address``), run two cold tasks, stop it (or leave); the phases' seconds."""
    start = time.perf_counter()
    cpu_before = machine_cpu_s()
    with RayExecutor(address=address, workers=2, short_tasks=True) as executor:
        started = time.perf_counter()
        start_cpu = machine_cpu_s() - cpu_before
        processes = ray_processes_cpu_s() if address is None else {}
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
    parser.add_argument("--address", default=None, help="join this running instance (e.g. auto) instead of starting one")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--one-round", action="store_true", help=argparse.SUPPRESS)  # a round's own process
    args = parser.parse_args()
    if args.one_round:
        try:
            print(json.dumps(one_round(args.address)))
        except CrowdlensError as error:  # e.g. no instance at --address
            sys.exit(f"error: {error}")
        return
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    round_command = [sys.executable, __file__, "--one-round"] + ([] if args.address is None else ["--address", args.address])
    rounds: list[dict[str, Any]] = []
    for _ in range(args.rounds):
        finished = subprocess.run(round_command, stdout=subprocess.PIPE, text=True)
        if finished.returncode != 0:
            sys.exit(finished.returncode)  # the round has said why on stderr
        rounds.append(json.loads(finished.stdout))
    report: dict[str, Any] = {"address": args.address, "rounds": rounds}
    for key in PHASES:
        values = [float(r[key]) for r in rounds]
        report[key] = {"median": round(statistics.median(values), 2), "min": min(values), "max": max(values)}
    if args.json:
        print(json.dumps(report))
        return
    for key in PHASES:
        figure = report[key]
        print(f"{key:18s} median {figure['median']:5.2f}  range {figure['min']:.2f}–{figure['max']:.2f}")
    if args.address is not None:
        return
    print("CPU of Ray's processes after the start (last round):")
    for name, seconds in rounds[-1]["ray_process_cpu_s"].items():
        print(f"  {seconds:5.2f} s  {name}")


if __name__ == "__main__":
    main()
