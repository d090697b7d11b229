"""How a demonstration dataset is generated (paper §V.B); embedded in every dataset file."""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Literal

from crowdlens.config.core import check_seeds
from crowdlens.config.sim import SimConfig, SocialForceParams

Expert = Literal["orca", "force"]
EXPERTS: tuple[str, ...] = typing.get_args(Expert)

DEFAULT_OBSERVATION: Literal["ego"] = "ego"
"""The observation of ``data export`` and the Gymnasium env unless one is asked for: the ego-centric rows (N, 13)
(``crowdlens.sim.observe``)."""
GENERATE_WORKERS = 1
"""``generate``'s processes per batch without ``--workers``: this process alone, usually the fastest (numba steps
the whole batch)."""
GENERATE_BATCH_SIZE = 1024
"""Episodes ``generate`` steps together and writes per batch without ``--batch-size`` (the episodes do not depend on it)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class GenerateConfig:
    """A demonstration dataset: the environment, the expert and the episodes."""

    sim: SimConfig = field(default_factory=SimConfig)
    """The simulator; ``sim.human_action_quantization`` is the humans' quantization flag."""
    expert: Expert = "orca"
    """Robot expert, ``orca`` or ``force``; its velocity is always quantized to the 81 actions."""
    expert_safety_space: float = 0.1
    """Extra clearance (m) of the ORCA expert. The paper does not give one. With both robot and
    human actions quantized, ORCA's tight passes (0.04 m mean minimum separation) turn into
    contact: 500 demonstrations of 4-human circle crossing collide in 35 % of episodes with
    0 m, 8 % with 0.05 m, 1.8 % with 0.1 m (success 98 %), 1.8 % with 0.15 m (measured). 0.1 m
    keeps an expert that mostly succeeds — the data still holds some failures — and stays
    close to CrowdNav's ORCA (CrowdNav's imitation-learning demos use 0.15 m)."""
    social_force: SocialForceParams = field(default_factory=SocialForceParams)
    """Gains of the ``force`` expert."""
    episodes: int = 500
    """Number of episodes (paper: 500)."""
    seed: int = 0
    """Root seed: episode i has episode seed ``seed + i`` (``crowdlens.seeding``)."""
    viz_topics: bool = True
    """Also write the viewer topics (``/viz/*``, foxglove schemas) for Foxglove and Rerun."""

    def __post_init__(self) -> None:
        if self.expert not in EXPERTS:
            raise ValueError(f"unknown expert {self.expert!r}; choose one of {', '.join(EXPERTS)}")
        if self.episodes < 1:
            raise ValueError("episodes must be at least 1")
        check_seeds(self.seed, self.episodes)
        if self.expert_safety_space < 0:
            raise ValueError("expert_safety_space must be non-negative")
