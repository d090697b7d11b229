"""Episode recording cost: ms and KiB per episode .rrd, for synthetic LDM episodes.

Each episode is a real ORCA rollout (circle crossing, 4 humans + the robot by default) with a
synthetic LDM trace that switches controllers a few times. The timing covers what the
evaluation pays per episode: building the columns, the RecordingStream, the atomic save.

    python benchmarks/recordings.py [--json] [--episodes 100] [--humans 4]

Reference (ecosystem.md §1e, rerun-sdk 0.41, same 2-core CPU): 8.8 ms per 100-step,
6-agent episode with send_columns, stream creation included.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from crowdlens.config import SimConfig
from crowdlens.eval.records import Controller, EvalEpisode
from crowdlens.sim.policies import make_policy
from crowdlens.sim.rollout import EpisodeRecord, policy_controller, run_episodes
from crowdlens.viz.blueprints import episode_blueprint, save_blueprint
from crowdlens.viz.rerun_log import write_episode_recording


def synthetic_episode(record: EpisodeRecord, rng: np.random.Generator) -> EvalEpisode:
    """An LDM episode over a real rollout: G oscillates around δ, so the controller switches."""
    steps = np.arange(record.length)
    ldm = 10.0 + 2.0 * np.sin(steps / 3.0 + rng.uniform(0, 2 * np.pi)) + rng.normal(0, 0.2, record.length)
    delta = np.full(record.length, 11.0)
    controller = np.where(ldm >= delta, Controller.FALLBACK, Controller.POLICY).astype(np.int8)
    return EvalEpisode(
        record=record,
        method="cql-ldm",
        ldm_value=ldm,
        delta=delta,
        novelty=np.full(record.length, np.nan),
        novelty_threshold=float("nan"),
        controller=controller,
        policy_action=rng.integers(0, 81, record.length),
        decision_ms=rng.uniform(1.0, 3.0, 16),
    )


def measure(episodes: list[EvalEpisode], directory: Path, *, embed: bool) -> dict[str, float]:
    blueprint = episode_blueprint() if embed else None
    start = time.perf_counter()
    paths = [
        write_episode_recording(
            ep,
            directory / f"ep{i:04d}.rrd",
            recording_id=f"bench-circle-cql-ldm-s{ep.record.episode_seed}",
            properties={"run_id": "bench", "encoder": "att", "k": 0.5},
            blueprint=blueprint,
        )
        for i, ep in enumerate(episodes)
    ]
    elapsed = time.perf_counter() - start
    sizes = np.array([p.stat().st_size for p in paths]) / 1024
    return {
        "embedded_blueprint": embed,
        "episodes": len(episodes),
        "mean_steps": round(float(np.mean([ep.record.length for ep in episodes])), 1),
        "ms_per_episode": round(1e3 * elapsed / len(episodes), 2),
        "kib_per_episode": round(float(sizes.mean()), 1),
        "kib_min": round(float(sizes.min()), 1),
        "kib_max": round(float(sizes.max()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print a JSON list of records")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--humans", type=int, default=4)
    args = parser.parse_args()
    cfg = SimConfig(scenario="circle", n_humans=args.humans)
    rng = np.random.default_rng(0)
    controller = policy_controller(make_policy("orca", cfg), quantize=False)
    episodes = [synthetic_episode(r, rng) for r in run_episodes(cfg, controller, np.arange(args.episodes))]
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        measure(episodes[:5], Path(tmp) / "warmup", embed=False)
        for embed in (False, True):
            records.append(measure(episodes, Path(tmp) / f"embed{int(embed)}", embed=embed))
        blueprint_kib = save_blueprint(Path(tmp)).stat().st_size / 1024
    for rec in records:
        rec["humans"] = args.humans
        rec["rbl_kib"] = round(blueprint_kib, 1)
    if args.json:
        print(json.dumps(records))
        return
    print(f"{'blueprint':>10} {'episodes':>8} {'steps':>6} {'ms/ep':>7} {'KiB/ep':>7} {'KiB min-max':>12}")
    for rec in records:
        where = "embedded" if rec["embedded_blueprint"] else "shared"
        print(
            f"{where:>10} {rec['episodes']:>8} {rec['mean_steps']:>6} {rec['ms_per_episode']:>7} "
            f"{rec['kib_per_episode']:>7} {str(rec['kib_min']) + '-' + str(rec['kib_max']):>12}"
        )
    print(f"shared crowdlens.rbl: {blueprint_kib:.1f} KiB once per directory")


if __name__ == "__main__":
    main()
