"""Training speed and memory: the bars of the architecture step (issue 9), measured on a real dataset.

    python benchmarks/train.py                       # all parts
    python benchmarks/train.py --parts cql,ensemble  # a subset
    python benchmarks/train.py --json

Parts:

* ``cql`` — CQL updates per second on the SARL encoder at batch 256 (the loop's step:
  batch gather, Double-DQN target, loss, backward, clip, Adam, metrics; the target table once per
  ``target_update_interval``), at 1 and 2 torch threads. ``--baseline DIR`` also times a checkout
  of an older crowdlens (e.g. ``git worktree add /tmp/old 5f4f047``) on the same data, in the
  same process order, alternating.
* ``ensemble`` — a step of the 4-member ensemble (members on two threads) against one member
  alone (2 threads).
* ``floor`` — the compute floor of one CQL update: its FLOPs (``torch.utils.flop_counter``) and
  this CPU's matmul rate at the update's largest GEMM (the SARL mlp1 on 256 × 5 rows), at 1 and 2
  threads; FLOPs over the peak rate is the fastest an update of this size can run (issue 9's
  2× and "4 members ≤ 2× one" bars are compared with it).
* ``reproduce`` — every training task of ``crowdlens reproduce`` (dataset, SARL and GCN
  policies, the SARL ensemble, flows, LDMs) on the task runner with all cores: the wall time and
  the peak resident memory of the driver and of the workers. ``--training-seeds 1`` (default)
  times one seed's trainings, the protocol the issue-9 bar names; ``reproduce`` itself trains 3.

The dataset is the paper's: 500 ORCA demonstrations of 4-human circle crossing (generated in a
temporary directory, 2 s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crowdlens.config import CQLConfig, GenerateConfig, PipelineConfig  # noqa: E402
from crowdlens.data.generate import generate_dataset  # noqa: E402
from crowdlens.data.loader import load_dataset  # noqa: E402
from crowdlens.train.cql import CQLTraining  # noqa: E402
from crowdlens.train.features import transition_tensors  # noqa: E402
from crowdlens.train.sinks import PhaseTimer  # noqa: E402

PARTS = ("cql", "ensemble", "floor", "reproduce")

BASELINE_STEP = """
import sys, time, copy, torch
root, data_path, threads, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, root)
torch.set_num_threads(threads)
from crowdlens.train.config import CQLConfig
from crowdlens.train.cql import build_q_network, cql_update, dataset_q_values
from crowdlens.train.features import transition_tensors, batch_indices, torch_init_scope
from crowdlens.data.loader import load_dataset
cfg = CQLConfig()
data = transition_tensors(load_dataset([data_path]).transitions, cfg.gamma)
with torch_init_scope(0):
    net = build_q_network("sarl", cfg)
target = copy.deepcopy(net)
opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)
n = len(data)
def run(first, count):
    table = None
    for step in range(first, first + count):
        if step % cfg.target_update_interval == 0 or table is None:
            target.load_state_dict(net.state_dict())
            table = dataset_q_values(target, data.next_obs, data.next_mask)
        idx = batch_indices(0, step, n, cfg.batch_size)
        cql_update(net, opt, data.take(idx), table[idx], cfg)
run(0, 20)
start = time.perf_counter()
run(20, steps)
print((time.perf_counter() - start) / steps)
"""


def cql_step_seconds(data: Any, threads: int, steps: int, members: int = 1, workers: int = 1) -> float:
    """Wall seconds per step of ``members`` CQL members (the loop's update, target tables included)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with CQLTraining(data, CQLConfig(), encoder="sarl", seeds=list(range(members)), timer=PhaseTimer(), workers=workers) as algo:
            for step in range(20):  # warm-up (first target table, allocator)
                algo.update(step)
            start = time.perf_counter()
            for step in range(20, 20 + steps):
                algo.update(step)
            return (time.perf_counter() - start) / steps
    finally:
        torch.set_num_threads(previous)


def baseline_step_seconds(root: Path, data_path: Path, threads: int, steps: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run(
        [sys.executable, "-c", BASELINE_STEP, str(root), str(data_path), str(threads), str(steps)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


def update_floor(data: Any, steps: int) -> dict[str, Any]:
    """FLOPs of one SARL CQL update at batch 256 and the matmul rate that bounds it from below."""
    from torch.utils.flop_counter import FlopCounterMode

    previous = torch.get_num_threads()
    report: dict[str, Any] = {}
    try:
        torch.set_num_threads(1)
        with CQLTraining(data, CQLConfig(), encoder="sarl", seeds=[0], timer=PhaseTimer()) as algo:
            for step in range(20):
                algo.update(step)
            counter = FlopCounterMode(display=False)
            with counter:
                for step in range(20, 30):
                    algo.update(step)
            start = time.perf_counter()
            for step in range(30, 30 + steps):
                algo.update(step)
            seconds = (time.perf_counter() - start) / steps
        flops = counter.get_total_flops() / 10
        report["update_mflop"] = round(flops / 1e6, 1)
        report["update_ms_1t"] = round(1e3 * seconds, 2)
        report["achieved_gflops_1t"] = round(flops / seconds / 1e9, 1)
        rows, d_in, d_out = 256 * 5, 150, 100  # mlp1's second layer on every human row of a batch
        a, b = torch.randn(rows, d_in), torch.randn(d_in, d_out)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for _ in range(50):
                a @ b
            start = time.perf_counter()
            for _ in range(500):
                a @ b
            rate = 2 * rows * d_in * d_out / ((time.perf_counter() - start) / 500)
            report[f"matmul_gflops_{threads}t"] = round(rate / 1e9, 1)
            report[f"floor_ms_one_member_{threads}t"] = round(1e3 * flops / rate, 2)
            report[f"floor_ms_four_members_{threads}t"] = round(4e3 * flops / rate, 2)
    finally:
        torch.set_num_threads(previous)
    return report


def median_of(fn: Any, rounds: int) -> tuple[float, list[float]]:
    values = [fn() for _ in range(rounds)]
    return statistics.median(values), values


def reproduce_trainings(root: Path, training_seeds: int) -> dict[str, Any]:
    """Run the dataset and every training task of the paper's pipeline (no detector benchmark,
    calibration or evaluation) on all cores; wall time and peak memory."""
    from crowdlens.experiments.pipeline import Pipeline
    from crowdlens.experiments.tasks import run_tasks
    from crowdlens.train.resources import usable_cores

    pipeline = Pipeline(PipelineConfig(training_seeds=training_seeds), root)
    tasks = [t for t in pipeline.tasks() if t.name.startswith(("generate", "train "))]
    start = time.perf_counter()
    seconds = run_tasks(tasks, workers=usable_cores())
    wall = time.perf_counter() - start
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB → MiB (Linux)
    return {
        "training_seeds": training_seeds,
        "wall_s": round(wall, 1),
        "workers": usable_cores(),
        "task_s": {name: round(s, 1) for name, s in seconds.items()},
        "peak_rss_worker_mib": round(children, 0),
        "peak_rss_driver_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default=",".join(PARTS))
    parser.add_argument("--steps", type=int, default=300, help="timed steps per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="measurements per figure (median reported)")
    parser.add_argument("--baseline", type=Path, default=None, help="a checkout of an older crowdlens to time beside this one")
    parser.add_argument(
        "--training-seeds", type=int, default=1, help="seeds of the reproduce part (1: the single-seed protocol the issue-9 bar names)"
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    parts = [p for p in args.parts.split(",") if p]
    report: dict[str, Any] = {"cpu": os.cpu_count(), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        data_path = Path(tmp) / "circle4.mcap"
        generate_dataset(data_path, GenerateConfig())
        data = transition_tensors(load_dataset([data_path]).transitions, CQLConfig().gamma)
        report["transitions"] = len(data)
        if "cql" in parts:
            for threads in (1, 2):
                med, runs = median_of(lambda threads=threads: cql_step_seconds(data, threads, args.steps), args.rounds)
                report[f"cql_updates_per_s_{threads}t"] = round(1 / med, 1)
                report[f"cql_ms_per_step_{threads}t_runs"] = [round(1e3 * r, 2) for r in runs]
                if args.baseline is not None:
                    med_b, runs_b = median_of(lambda t=threads: baseline_step_seconds(args.baseline, data_path, t, args.steps), args.rounds)
                    report[f"baseline_updates_per_s_{threads}t"] = round(1 / med_b, 1)
                    report[f"baseline_ms_per_step_{threads}t_runs"] = [round(1e3 * r, 2) for r in runs_b]
                    report[f"speedup_{threads}t"] = round(med_b / med, 2)
        if "ensemble" in parts:
            one, _ = median_of(lambda: cql_step_seconds(data, 2, args.steps // 2), args.rounds)
            four, _ = median_of(lambda: cql_step_seconds(data, 1, args.steps // 2, members=4, workers=2), args.rounds)
            serial, _ = median_of(lambda: cql_step_seconds(data, 2, args.steps // 4, members=4, workers=1), args.rounds)
            report["ensemble"] = {
                "one_member_ms_2t": round(1e3 * one, 2),
                "four_members_two_threads_ms": round(1e3 * four, 2),
                "four_members_serial_2t_ms": round(1e3 * serial, 2),
                "four_over_one": round(four / one, 2),
            }
        if "floor" in parts:
            report["floor"] = update_floor(data, args.steps)
        if "reproduce" in parts:
            report["reproduce_trainings"] = reproduce_trainings(Path(tmp) / "run", args.training_seeds)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    for key, value in report.items():
        print(f"{key:<36} {value}")


if __name__ == "__main__":
    main()
