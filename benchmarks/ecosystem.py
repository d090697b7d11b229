"""Ecosystem bars of issue 13: CLI start-up, episode videos, the Minari round trip, MCAP → Rerun.

* ``help_s``: wall time of ``crowdlens --help`` in a fresh process (median of 5; bar ≤ 0.3 s).
  ``help_bytecode_cached`` says whether crowdlens's compiled bytecode was on disk: without it
  (``PYTHONDONTWRITEBYTECODE=1`` on a fresh checkout, as in the sandbox this was written in)
  every start compiles the modules it imports again (0.01–0.04 s more on the 2-core VM).
* ``render_gif_s`` / ``render_mp4_s``: wall time of ``crowdlens render`` of a 40-step episode in a
  fresh process, start-up included (bar ≤ 5 s); the episode is the first 40-step one of an ORCA
  evaluation (circle crossing, 4 humans) made for the purpose.
* ``minari_round_trip``: export of a 20-episode dataset → ``minari.load_dataset`` →
  ``recover_environment()`` → the recovered env replays episode 0's actions to its observations.
* ``rrd_verify``: ``rerun mcap convert`` of a dataset with viewer topics, then ``rerun rrd verify``.
* ``bare_make_renders``: a fresh interpreter that imports only gymnasium makes
  ``crowdlens/CrowdNav-v0`` with ``render_mode="rgb_array"`` and renders a frame (crowdlens not in
  ``sys.modules`` before ``make``). ``gymnasium_hook_startup_ms``: what the installed hook adds to
  every interpreter start, from ``python -X importtime`` (median of 5, after one start that
  writes its bytecode).

    python benchmarks/ecosystem.py [--json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

BIN = Path(sys.executable).parent


def _wall(args: list[str], **kwargs: Any) -> float:
    start = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True, **kwargs)
    return time.perf_counter() - start


def help_bytecode_cached() -> bool:
    import crowdlens.cli

    return Path(importlib.util.cache_from_source(crowdlens.cli.__file__)).is_file()


def help_seconds(repeats: int = 5) -> float:
    _wall([str(BIN / "crowdlens"), "--help"])  # warm the OS file cache
    return statistics.median(_wall([str(BIN / "crowdlens"), "--help"]) for _ in range(repeats))


def render_seconds(root: Path) -> dict[str, Any]:
    run = root / "orca"
    subprocess.run(
        [str(BIN / "crowdlens"), "evaluate", "--method", "orca", "--episodes", "40", "--out", str(run)], check=True, capture_output=True
    )
    episodes = pl.read_parquet(run / "episodes.parquet")
    forty = episodes.filter(pl.col("steps") == 40)
    row = (forty if forty.height else episodes.with_columns(gap=(pl.col("steps") - 40).abs()).sort("gap")).row(0, named=True)
    out: dict[str, Any] = {"render_episode_steps": row["steps"]}
    for suffix in ("gif", "mp4"):
        video = root / f"episode.{suffix}"
        out[f"render_{suffix}_s"] = _wall(
            [str(BIN / "crowdlens"), "render", str(run), "--episode", str(row["episode_seed"]), "--out", str(video)]
        )
        out[f"render_{suffix}_kib"] = round(video.stat().st_size / 1024, 1)
    return out


def minari_round_trip(root: Path) -> dict[str, Any]:
    import minari

    from crowdlens.config import GenerateConfig
    from crowdlens.data.export import export_minari, split_episodes
    from crowdlens.data.generate import generate_dataset
    from crowdlens.data.loader import load_transitions

    path = root / "demo.mcap"
    generate_dataset(path, GenerateConfig(episodes=20, viz_topics=False))
    start = time.perf_counter()
    report = export_minari(path, root / "minari")
    export_s = time.perf_counter() - start
    os.environ["MINARI_DATASETS_PATH"] = str(root / "minari")
    start = time.perf_counter()
    dataset = minari.load_dataset(str(report.dataset_id))
    env = dataset.recover_environment()
    episode = next(dataset.iterate_episodes())
    expected = split_episodes(load_transitions(path), "ego")
    obs, _ = env.reset(seed=expected.seeds[0])
    replayed = [obs] + [env.step(int(a))[0] for a in episode.actions]
    ok = env.observation_space == dataset.observation_space and bool(np.allclose(np.stack(replayed), episode.observations, atol=1e-5))
    return {
        "minari_round_trip": ok,
        "minari_export_s": round(export_s, 3),
        "minari_load_recover_replay_s": round(time.perf_counter() - start, 3),
        "minari_observation_space": str(dataset.observation_space),
    }


def rrd_verify(root: Path) -> dict[str, Any]:
    from crowdlens.config import GenerateConfig
    from crowdlens.data.generate import generate_dataset

    path, rrd = root / "viz.mcap", root / "viz.rrd"
    generate_dataset(path, GenerateConfig(episodes=50, viz_topics=True))
    start = time.perf_counter()
    subprocess.run([str(BIN / "rerun"), "mcap", "convert", str(path), "-o", str(rrd)], check=True, capture_output=True)
    verify = subprocess.run([str(BIN / "rerun"), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    return {
        "rrd_verify": verify.returncode == 0,
        "rrd_verify_output": (verify.stdout + verify.stderr).strip().splitlines()[-1],
        "mcap_convert_verify_s": round(time.perf_counter() - start, 3),
    }


_BARE_MAKE = (
    "import sys, gymnasium as gym\n"
    "assert 'crowdlens' not in sys.modules\n"
    "env = gym.make('crowdlens/CrowdNav-v0', render_mode='rgb_array')\n"
    "env.reset(seed=0)\n"
    "assert env.render().shape == (480, 480, 3)\n"
)


def gymnasium_hook() -> dict[str, Any]:
    bare = subprocess.run([sys.executable, "-c", _BARE_MAKE], capture_output=True, text=True)
    environment = {key: value for key, value in os.environ.items() if key != "PYTHONDONTWRITEBYTECODE"}

    def hook_microseconds() -> int | None:
        trace = subprocess.run([sys.executable, "-X", "importtime", "-c", "pass"], capture_output=True, text=True, env=environment)
        rows = [line.split("|") for line in trace.stderr.splitlines() if line.rstrip().endswith("crowdlens_gymnasium_hook")]
        return int(rows[0][1]) if rows else None  # cumulative time of the hook's import, µs; None: no hook installed

    if hook_microseconds() is None:  # (this first start also writes the bytecode)
        return {"bare_make_renders": bare.returncode == 0, "gymnasium_hook_startup_ms": None}
    startups = [hook_microseconds() or 0 for _ in range(5)]
    return {"bare_make_renders": bare.returncode == 0, "gymnasium_hook_startup_ms": round(statistics.median(startups) / 1000, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    results: dict[str, Any] = {"help_s": round(help_seconds(), 3), "help_bytecode_cached": help_bytecode_cached()}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        results.update({k: round(v, 3) if isinstance(v, float) else v for k, v in render_seconds(root).items()})
        results.update(minari_round_trip(root))
        results.update(rrd_verify(root))
    results.update(gymnasium_hook())
    if args.json:
        print(json.dumps(results, indent=2))
        return
    width = max(map(len, results))
    for key, value in results.items():
        print(f"{key:<{width}}  {value}")


if __name__ == "__main__":
    main()
