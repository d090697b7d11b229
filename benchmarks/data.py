"""Dataset throughput: ``crowdlens generate`` (simulate + MCAP write) and the loader.

    python benchmarks/data.py [--json] [--repeats 5]

Measured, each as the median of ``--repeats`` runs (other jobs share the CPU, so single runs
are noisy):

* simulate: 500 ORCA demonstrations, 4 humans, one batch, numba kernels already loaded;
* write: encoding + MCAP writing of those episodes, with and without the viewer topics;
* generate work: ``generate_dataset`` end to end (simulate + write + hash), with and without viz;
* CLI: the wall time of ``python cli.py generate ... --json`` in a fresh process, split into the
  work it reports and the rest (interpreter start-up, imports, numba cache load, file hash);
  interpreter start-up + import of the CLI and the generator is also timed alone;
* loader: ``load_transitions`` of a file with ≥ 50k transitions, in-process and in a fresh process
  (imports included), with and without viz topics in the file.

Reference (crowdnav.md): CrowdNav + Python-RVO2 generates 500 ORCA demonstrations (5 humans)
in 4.0 s on this 2-core CPU. Bars (issue #3): generate work ≤ 2 s; 50k transitions load < 1 s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CROWDNAV_500_DEMOS_S = 4.0


def _median(values: list[float]) -> float:
    return round(statistics.median(values), 3)


def _wall(cmd: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=True)
    return time.perf_counter() - start, proc.stdout


def measure(repeats: int, tmp: Path) -> dict[str, float]:
    from crowdlens.data.generate import generate_config, generate_dataset, simulate
    from crowdlens.data.loader import load_transitions
    from crowdlens.data.mcap_io import DatasetWriter

    results: dict[str, float] = {}
    cfg = generate_config(episodes=500, n_humans=4)
    simulate(cfg, cfg.episode_seeds[:8])  # numba kernels: compile or load from cache once
    sims, records = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        records = simulate(cfg, cfg.episode_seeds)
        sims.append(time.perf_counter() - start)
    results["simulate_s"] = _median(sims)
    results["transitions_500"] = sum(r.length for r in records)
    for viz in (True, False):
        writes = []
        for _ in range(repeats):
            start = time.perf_counter()
            with open(tmp / "w.mcap", "wb") as stream:
                writer = DatasetWriter(stream, viz_topics=viz)
                for record in records:
                    writer.write_episode(record)
                writer.finish({})
            writes.append(time.perf_counter() - start)
        results[f"write_s{'' if viz else '_no_viz'}"] = _median(writes)
        work = []
        for _ in range(repeats):
            start = time.perf_counter()
            generate_dataset(tmp / "g.mcap", generate_config(episodes=500, n_humans=4, viz_topics=viz))
            work.append(time.perf_counter() - start)
        results[f"generate_work_s{'' if viz else '_no_viz'}"] = _median(work)
    two = []
    for _ in range(repeats):
        start = time.perf_counter()
        simulate(cfg, cfg.episode_seeds, workers=2)
        two.append(time.perf_counter() - start)
    results["simulate_s_2_workers"] = _median(two)

    # a fresh CLI process: total wall time vs the work it reports
    cli = [sys.executable, str(ROOT / "cli.py"), "generate", "--episodes", "500", "--humans", "4", "--json"]
    walls, works = [], []
    for _ in range(repeats):
        wall, out = _wall([*cli, "--out", str(tmp / "cli.mcap")])
        report = json.loads(out)
        walls.append(wall)
        works.append(report["simulate_s"] + report["write_s"])
    results["cli_wall_s"] = _median(walls)
    results["cli_reported_work_s"] = _median(works)
    results["cli_overhead_s"] = _median([w - k for w, k in zip(walls, works, strict=True)])
    startup = [_wall([sys.executable, "-c", "import crowdlens.cli, crowdlens.data.generate"])[0] for _ in range(repeats)]
    results["startup_import_s"] = _median(startup)
    results["startup_bare_python_s"] = _median([_wall([sys.executable, "-c", "pass"])[0] for _ in range(repeats)])

    # loader: ≥ 50k transitions
    for viz in (True, False):
        path = tmp / f"big{int(viz)}.mcap"
        generate_dataset(path, generate_config(episodes=1650, n_humans=4, viz_topics=viz))
        loads, n = [], 0
        for _ in range(repeats):
            start = time.perf_counter()
            n = len(load_transitions(path))
            loads.append(time.perf_counter() - start)
        suffix = "" if viz else "_no_viz"
        results["load_transitions"] = n
        results[f"load_50k_s{suffix}"] = _median(loads)
        code = f"from crowdlens.data.loader import load_transitions; load_transitions({str(path)!r})"
        results[f"load_50k_fresh_process_s{suffix}"] = _median([_wall([sys.executable, "-c", code])[0] for _ in range(repeats)])
        results[f"file_mib{suffix}"] = round(path.stat().st_size / 2**20, 2)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        results = measure(args.repeats, Path(tmp))
    if args.json:
        print(json.dumps(results))
        return
    rows = [
        ("simulate 500 demos (4 humans, 1 batch)", results["simulate_s"], "s"),
        ("  same, 2 worker processes", results["simulate_s_2_workers"], "s"),
        ("MCAP write (viz topics)", results["write_s"], "s"),
        ("MCAP write (no viz)", results["write_s_no_viz"], "s"),
        (f"generate work (viz)   [bar 2 s; CrowdNav {CROWDNAV_500_DEMOS_S} s]", results["generate_work_s"], "s"),
        ("generate work (no viz)", results["generate_work_s_no_viz"], "s"),
        ("CLI generate, fresh process, wall", results["cli_wall_s"], "s"),
        ("  work it reports (simulate + write)", results["cli_reported_work_s"], "s"),
        ("  rest (start-up, imports, numba cache load, hash)", results["cli_overhead_s"], "s"),
        ("interpreter start-up + import (cli, generate)", results["startup_import_s"], "s"),
        ("bare interpreter start-up", results["startup_bare_python_s"], "s"),
        (f"load {results['load_transitions']} transitions (viz file)   [bar 1 s]", results["load_50k_s"], "s"),
        ("  same, fresh process incl. imports", results["load_50k_fresh_process_s"], "s"),
        ("load (no-viz file)", results["load_50k_s_no_viz"], "s"),
        ("  same, fresh process incl. imports", results["load_50k_fresh_process_s_no_viz"], "s"),
        ("file size, viz / no viz", f"{results['file_mib']} / {results['file_mib_no_viz']}", "MiB"),
    ]
    print(f"transitions in 500 demos: {results['transitions_500']}; medians of {args.repeats} runs")
    for label, value, unit in rows:
        print(f"{label:<62} {value!s:>12} {unit}")


if __name__ == "__main__":
    main()
