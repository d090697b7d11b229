"""Run rule-based robots over episodes and summarize outcomes (``crowdlens simulate``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from crowdlens.config import SimConfig
from crowdlens.sim.policies import OrcaExpert, RobotPolicy, SocialForcePolicy
from crowdlens.sim.rollout import EpisodeRecord, policy_controller, run_episodes


def make_policy(name: str, cfg: SimConfig, *, safety_space: float = 0.0) -> RobotPolicy:
    """A rule-based robot policy by name: ``orca`` (with ``safety_space`` in m) or ``force``."""
    if name == "orca":
        return OrcaExpert(dt=cfg.dt, orca=cfg.orca, safety_space=safety_space)
    if name == "force":
        return SocialForcePolicy(dt=cfg.dt)
    raise ValueError(f"unknown policy {name!r}")


def run_policy_episodes(
    cfg: SimConfig,
    policy: str,
    episode_seeds: Sequence[int] | np.ndarray,
    *,
    quantize: bool = False,
    batch_size: int = 1024,
    on_episode_end: Callable[[int], None] | None = None,
) -> list[EpisodeRecord]:
    controller = policy_controller(make_policy(policy, cfg), quantize=quantize)
    return run_episodes(cfg, controller, episode_seeds, batch_size=batch_size, on_episode_end=on_episode_end)


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, float | int | None]:
    """Outcome rates, mean navigation time over successes (s) and mean minimum separation (m)."""
    outcomes = np.array([r.outcome for r in records])
    n = len(records)
    success = outcomes == "success"
    return {
        "episodes": n,
        "success_rate": float(success.mean()),
        "collision_rate": float((outcomes == "collision").mean()),
        "timeout_rate": float((outcomes == "timeout").mean()),
        "nav_time": float(np.mean([r.nav_time for r in records if r.outcome == "success"])) if success.any() else None,
        "min_separation": float(np.mean([r.min_separation for r in records])),
    }
