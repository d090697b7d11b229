"""``crowdlens simulate``: a rule-based robot over seeded episodes, summarized like an evaluation.

The robot policy is the method spec of the same name (``orca``: the ORCA expert without safety
space; ``force``: the social-force policy), and the rates come from the evaluation tables'
``summarize``, so ``simulate`` and ``evaluate`` count outcomes the same way. Nothing is written.
"""

from __future__ import annotations

from collections.abc import Callable

import polars as pl

from crowdlens.config import SimulateConfig
from crowdlens.eval.methods import Models, method_spec
from crowdlens.eval.metrics import RunKeys, episodes_frame, summarize
from crowdlens.eval.runner import run_method
from crowdlens.seeding import episode_seeds


def simulate(cfg: SimulateConfig, *, on_episode_end: Callable[[int], None] | None = None) -> pl.DataFrame:
    """Run ``cfg.episodes`` episodes of the rule-based robot; the one-row summary table."""
    method = method_spec(cfg.policy)
    controller = method.controller(Models(), cfg.sim)
    result = run_method(
        cfg.sim,
        method.name,
        controller,
        episode_seeds(cfg.seed, cfg.episodes),
        batch_size=cfg.batch_size,
        ct_samples=0,
        on_episode_end=on_episode_end,
    )
    keys = RunKeys(run_id="simulate", method=method.name, encoder=None, scenario=cfg.sim.scenario, humans=cfg.sim.n_humans)
    frame = episodes_frame(result.episodes, keys)
    return summarize(frame)
