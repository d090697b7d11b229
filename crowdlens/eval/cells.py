"""An evaluation *cell*: one method with its parameters on one scenario and crowd size.

Shared by the protocol (``crowdlens.experiments.protocol``), which lists the paper's cells,
and the report (``crowdlens.viz.report``), which lays them out.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Cell:
    """One evaluation run of the protocol.

    Attributes:
        name: directory name under ``eval/``.
        method: ``cql``, ``cql-ldm``, ``cql-esm``, ``cql-esm-ne``, ``force`` or ``orca``.
        encoder: ``sarl``, ``gcn`` or None for rule-based methods.
        scenario: ``circle``, ``street`` or ``static``.
        humans: crowd size.
        k: LDM threshold coefficient (``cql-ldm``), else None.
        novelty_quantile: ESM-NE threshold as a training-novelty quantile, else None.
    """

    name: str
    method: str
    encoder: str | None
    scenario: str
    humans: int
    k: float | None = None
    novelty_quantile: float | None = None
