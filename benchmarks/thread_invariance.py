"""Whether a training's checkpoint depends on its torch thread count on this CPU (issue 9).

    python benchmarks/thread_invariance.py [--threads 2] [--json]

Trains each model kind briefly with ``crowdlens train … --threads 1`` and again with ``--threads N``
on the same data and seed, and compares the two checkpoints tensor for tensor: the SARL and the
GCN policy (200 CQL updates), the flow (150 updates) and the LDM (500 updates, 200 of them the
warm start), on a 100-demonstration dataset. A kind whose tensors are equal can be given more
threads without changing its result on this CPU and torch build; a kind whose are not has
reductions whose summation order follows the thread count. Nothing here holds for another CPU
or torch build: `crowdlens reproduce` fixes one thread per training for that reason.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from safetensors.torch import load_file

CLI = [sys.executable, str(Path(__file__).resolve().parents[1] / "cli.py")]
DEMOS = 100


def crowdlens(*args: str) -> None:
    """Run one crowdlens command quietly; its stderr's last line if it fails."""
    done = subprocess.run([*CLI, *args, "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise SystemExit(f"crowdlens {' '.join(args[:2])} failed: {last}")


def largest_difference(a: Path, b: Path) -> float:
    """The largest absolute difference between two checkpoints' tensors (0.0: equal)."""
    left, right = load_file(a), load_file(b)
    if left.keys() != right.keys():
        raise ValueError(f"{a} and {b} hold different tensors")
    return max(float((left[k].double() - right[k].double()).abs().max()) if left[k].numel() else 0.0 for k in left)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="the thread count compared with 1")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.threads < 2:
        parser.error("--threads must be at least 2")
    report: dict[str, object] = {"threads": [1, args.threads]}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = root / "circle4.mcap"
        crowdlens("generate", "--episodes", str(DEMOS), "--out", str(data))
        # The flow and the LDM always build on the 1-thread policy (and the LDM on the 1-thread
        # flow), so each comparison sees only its own training's thread count.
        policy = root / "t1" / "sarl" / "policy.safetensors"
        flow = root / "t1" / "flow" / "flow.safetensors"
        for threads in (1, args.threads):
            run = root / f"t{threads}"
            common = ["--dataset", str(data), "--threads", str(threads)]
            for encoder in ("sarl", "gcn"):
                crowdlens("train", "policy", *common, "--encoder", encoder, "--out", str(run / encoder), "--set", "n_steps=200")
            crowdlens("train", "flow", *common, "--policy", str(policy), "--out", str(run / "flow"), "--set", "max_steps=150")
            ldm_steps = ["--set", "n_steps=300", "--set", "warm_start_steps=200"]
            crowdlens("train", "ldm", *common, "--policy", str(policy), "--flow", str(flow), "--out", str(run / "ldm"), *ldm_steps)
        files = {
            "sarl policy": "sarl/policy.safetensors",
            "gcn policy": "gcn/policy.safetensors",
            "flow": "flow/flow.safetensors",
            "ldm": "ldm/ldm.safetensors",
        }
        for kind, name in files.items():
            report[kind] = {"largest_difference": largest_difference(root / "t1" / name, root / f"t{args.threads}" / name)}
    if args.json:
        print(json.dumps(report))
        return
    for kind in files:
        difference = report[kind]["largest_difference"]  # type: ignore[index]
        verdict = "equal" if difference == 0 else f"differ (largest |Δ| {difference:.3g})"
        print(f"{kind:12s} 1 vs {args.threads} threads: {verdict}")


if __name__ == "__main__":
    main()
