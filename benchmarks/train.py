"""Time the paper's training set at default hyperparameters, component by component.

The paper's set: one SARL policy, the 4-member SARL ensemble, one GCN policy, and a flow and an
LDM on each encoder's policy, on 500 episodes of 4-human circle crossing (≈ 20k–30k
transitions). The issue's bar is 30 min on a 2-core CPU (aim: ≤ 20 min).

    python benchmarks/train.py                   # everything, default settings
    python benchmarks/train.py --scale 0.1       # 10 % of every step budget, extrapolated
    python benchmarks/train.py --only sarl,flow_sarl --json

``--scale`` runs each component with a fraction of its steps and extrapolates the loop time
linearly (fixed costs such as latents and labels are not scaled). The ensemble is timed as one
member × 4 unless ``--full-ensemble`` is given (``--workers 2`` trains two members at a time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crowdlens.train.config import CQLConfig, FlowConfig, LDMConfig  # noqa: E402

from crowdlens.data.transitions import TransitionArrays  # noqa: E402
from crowdlens.train.cql import train_ensemble, train_policy  # noqa: E402
from crowdlens.train.features import synthetic_transitions  # noqa: E402
from crowdlens.train.flow import train_flow  # noqa: E402
from crowdlens.train.ldm import train_ldm  # noqa: E402

COMPONENTS = ("sarl", "gcn", "ensemble", "flow_sarl", "flow_gcn", "ldm_sarl", "ldm_gcn")
LOOP_PHASES = ("sample", "forward", "backward", "optimizer", "target_table", "eval", "checkpoint")


def dataset(episodes: int, seed: int) -> TransitionArrays:
    """The benchmark dataset.

    HOOK: replace with the simulator's ORCA rollouts (``crowdlens.sim``, 500 episodes of 4-human
    circle crossing) or a loaded MCAP dataset once they exist; the synthetic stand-in has the
    same shapes and a similar size (≈ 26k transitions for 500 episodes).
    """
    return synthetic_transitions(episodes, n_humans=4, seed=seed)


def scaled(cfg: Any, scale: float) -> Any:
    """``cfg`` with every step budget multiplied by ``scale`` (cadences kept consistent)."""
    if scale == 1.0:
        return cfg
    if isinstance(cfg, CQLConfig):
        steps = max(cfg.log_every, int(round(cfg.n_steps * scale / cfg.log_every)) * cfg.log_every)
        return dataclasses.replace(cfg, n_steps=steps)
    if isinstance(cfg, FlowConfig):
        steps = max(cfg.eval_every, int(round(cfg.max_steps * scale / cfg.eval_every)) * cfg.eval_every)
        return dataclasses.replace(cfg, max_steps=steps, patience=10**6)  # no early stop: time the budget
    if isinstance(cfg, LDMConfig):
        warm = int(round(cfg.warm_start_steps * scale / cfg.log_every)) * cfg.log_every
        steps = max(cfg.log_every, int(round(cfg.n_steps * scale / cfg.log_every)) * cfg.log_every)
        return dataclasses.replace(cfg, warm_start_steps=warm, n_steps=steps)
    raise TypeError(type(cfg))


def extrapolate(wall: float, timing: dict[str, float], scale: float) -> float:
    """Wall time with the loop phases scaled up by 1/scale."""
    loop = sum(v for k, v in timing.items() if k in LOOP_PHASES)
    return wall - loop + loop / scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of every step budget to run")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workers", type=int, default=1, help="ensemble members trained concurrently")
    parser.add_argument("--full-ensemble", action="store_true", help="train all 4 members instead of 1 × 4")
    parser.add_argument("--only", default=",".join(COMPONENTS), help="comma-separated subset of the components")
    parser.add_argument("--out", type=Path, default=None, help="keep the artifacts here (default: a temp dir)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    only = [c.strip() for c in args.only.split(",") if c.strip()]
    unknown = set(only) - set(COMPONENTS)
    if unknown:
        parser.error(f"unknown components {sorted(unknown)}")

    start = time.perf_counter()
    data = dataset(args.episodes, args.seed)
    data_seconds = time.perf_counter() - start
    cql = scaled(CQLConfig(), args.scale)
    flow_cfg = scaled(FlowConfig(), args.scale)
    ldm_cfg = scaled(LDMConfig(), args.scale)
    # Budgets are rounded to whole log/eval intervals, so the scale actually run differs per component.
    scales = {
        "cql": cql.n_steps / CQLConfig().n_steps,
        "flow": flow_cfg.max_steps / FlowConfig().max_steps,
        "ldm": ldm_cfg.total_steps / LDMConfig().total_steps,
    }
    hashes = {"benchmark": "synthetic"}
    report: dict[str, Any] = {
        "transitions": len(data),
        "episodes": args.episodes,
        "scale": args.scale,
        "threads": args.threads,
        "dataset_seconds": round(data_seconds, 2),
        "components": {},
    }
    common = {"dataset_hashes": hashes, "progress": not args.json, "threads": args.threads}

    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        policies: dict[str, Path] = {}
        flows: dict[str, Path] = {}

        def record(name: str, wall: float, timing: dict[str, float], scale: float, **extra: Any) -> None:
            report["components"][name] = {
                "seconds": round(extrapolate(wall, timing, scale), 1),
                "measured_seconds": round(wall, 1),
                "phases": {k: round(v, 2) for k, v in sorted(timing.items())},
                **extra,
            }

        for enc in ("sarl", "gcn"):
            needs_policy = enc in only or f"flow_{enc}" in only or f"ldm_{enc}" in only
            if needs_policy:
                r = train_policy(data, cql, encoder=enc, seed=args.seed, out_dir=root / f"policy_{enc}", **common)
                policies[enc] = r.checkpoint
                if enc in only:
                    record(
                        enc,
                        r.wall_time_s,
                        r.timing_s,
                        scales["cql"],
                        steps=r.steps,
                        final_agreement=round(r.final_metrics["final/agreement"], 4),
                    )
        if "ensemble" in only:
            members = 4 if args.full_ensemble else 1
            e = train_ensemble(
                data, cql, encoder="sarl", seed=args.seed + 100, members=members, out_dir=root / "ensemble", workers=args.workers, **common
            )
            timing: dict[str, float] = {}
            for m in e.members:
                for k, v in m.timing_s.items():
                    timing[k] = timing.get(k, 0.0) + v
            # Members run ``workers`` at a time, so their summed loop time overlaps in wall time.
            parallel = max(1, min(args.workers, members))
            loop = sum(v for k, v in timing.items() if k in LOOP_PHASES) / parallel
            projected = e.wall_time_s - loop + loop / scales["cql"]
            multiplier = 4 / members
            report["components"]["ensemble"] = {
                "seconds": round(projected * multiplier, 1),
                "measured_seconds": round(e.wall_time_s * multiplier, 1),
                "phases": {k: round(v * multiplier, 2) for k, v in sorted(timing.items())},
                "members_trained": members,
                "workers": args.workers,
            }
        for enc in ("sarl", "gcn"):
            if f"flow_{enc}" in only or f"ldm_{enc}" in only:
                f = train_flow(policies[enc], data, flow_cfg, seed=args.seed, out_dir=root / f"flow_{enc}", **common)
                flows[enc] = f.checkpoint
                if f"flow_{enc}" in only:
                    record(
                        f"flow_{enc}",
                        f.wall_time_s,
                        f.timing_s,
                        scales["flow"],
                        steps=f.steps,
                        heldout_nll=round(f.heldout_nll, 3),
                        m=round(f.stats.m, 3),
                        sigma=round(f.stats.sigma, 3),
                    )
            if f"ldm_{enc}" in only:
                ld = train_ldm(policies[enc], flows[enc], data, ldm_cfg, seed=args.seed, out_dir=root / f"ldm_{enc}", **common)
                record(
                    f"ldm_{enc}",
                    ld.wall_time_s,
                    ld.timing_s,
                    scales["ldm"],
                    steps=ld.steps,
                    td_error=round(ld.td_error, 4),
                    fallback_shares={f"{k:+g}": round(v, 3) for k, v in ld.fallback_shares.items()},
                )

    total = sum(c["seconds"] for c in report["components"].values())
    report["total_seconds"] = round(total, 1)
    report["total_minutes"] = round(total / 60, 2)
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{report['transitions']} transitions ({args.episodes} episodes), scale {args.scale}, {args.threads} threads")
    print(f"{'component':<10} {'seconds':>8}  phases (s)")
    for name, c in report["components"].items():
        phases = ", ".join(f"{k} {v:.1f}" for k, v in c["phases"].items())
        print(f"{name:<10} {c['seconds']:>8.1f}  {phases}")
    print(f"{'total':<10} {total:>8.1f}  ({total / 60:.1f} min)")


if __name__ == "__main__":
    main()
