"""Which cells the paper's protocol (§V) evaluates, as typed method specs.

A *cell* is one evaluation run: a method with its parameters and models on one scenario and
crowd size. ``crowdlens reproduce`` evaluates every cell into ``<out>/eval/<cell.name>/``;
``crowdlens report`` reads the same list to lay out the paper's tables and figures, marking the
cells it does not find.
"""

from __future__ import annotations

from dataclasses import dataclass

from crowdlens.config import Scenario
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQL, CQLESM, CQLESMNE, CQLLDM, Force, MethodSpec

SCENARIOS: tuple[Scenario, ...] = ("circle", "street", "static")
HUMAN_COUNTS = (4, 6, 8)
FIG4_K = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0)
"""Fig. 4: δ = m + kσ over k ∈ [−1.5, 1] at 4 humans."""
FIG5_K = (-1.5, -1.0, -0.5, 0.0)
"""Fig. 5: k ∈ [−1.5, 0] at 6 and 8 humans."""
NOVELTY_QUANTILES = (0.5, 0.75, 0.9, 0.95, 0.99)
"""ESM-NE thresholds as quantiles of the ensemble's novelty on the training states.

The paper sweeps absolute thresholds ([0.1, 0.5] in Fig. 4, [0, 0.08] in Fig. 5) whose scale
depends on its Q-networks; quantiles of the training-data novelty (ThriftyDAgger's
calibration) carry over to any ensemble. The absolute value of each cell is recorded in its
tables (``novelty_threshold``).
"""

Key = tuple[str, str | None, str, int, float | None]
"""(method, encoder, scenario, humans, k) of one evaluated configuration."""


@dataclass(frozen=True, slots=True)
class Cell:
    """One evaluation run of the protocol.

    Attributes:
        name: directory name under ``eval/``.
        method: the method and its parameters.
        encoder: the policies' encoder (``sarl``, ``gcn``), None for rule-based methods.
        scenario: ``circle``, ``street`` or ``static``.
        humans: crowd size.
    """

    name: str
    method: MethodSpec
    encoder: str | None
    scenario: Scenario
    humans: int

    @property
    def k(self) -> float | None:
        """The LDM threshold coefficient, None without LDM."""
        return self.method.k if isinstance(self.method, CQLLDM) else None

    @property
    def novelty_quantile(self) -> float | None:
        """The ESM-NE threshold quantile, None without the novelty gate."""
        return self.method.novelty_quantile if isinstance(self.method, CQLESMNE) else None

    @property
    def key(self) -> Key:
        return (self.method.name, self.encoder, self.scenario, self.humans, self.k)


def cell(method: MethodSpec, encoder: str | None, scenario: Scenario, humans: int) -> Cell:
    """A cell named ``[<encoder>-]<method>_<scenario><humans>[_k<k>][_q<quantile>]``."""
    parts = [method.name if encoder is None else f"{encoder}-{method.name}", f"{scenario}{humans}"]
    if isinstance(method, CQLLDM):
        parts.append(f"k{method.k:+.1f}")
    if isinstance(method, CQLESMNE):
        parts.append(f"q{method.novelty_quantile:.2f}")
    return Cell("_".join(parts), method, encoder, scenario, humans)


def paper_cells() -> list[Cell]:
    """Every cell of Tables I–II and Figs. 3–5 (duplicates removed, in a stable order)."""
    cells: list[Cell] = [
        # Table I (4-human circle crossing, δ = m − 0.5σ)
        cell(CQL(), "sarl", "circle", 4),
        cell(CQLESM(), "sarl", "circle", 4),
        cell(CQLLDM(k=-0.5), "sarl", "circle", 4),
        cell(Force(), None, "circle", 4),
        # Table II (GCN encoder)
        cell(CQL(), "gcn", "circle", 4),
        cell(CQLLDM(k=-0.5), "gcn", "circle", 4),
        cell(CQLLDM(k=-3.5), "gcn", "circle", 4),
    ]
    for scenario in SCENARIOS:  # Fig. 3: the 9 settings
        for humans in HUMAN_COUNTS:
            cells += [
                cell(CQL(), "sarl", scenario, humans),
                cell(CQLLDM(k=-0.5), "sarl", scenario, humans),
                cell(Force(), None, scenario, humans),
            ]
    for humans, ks in ((4, FIG4_K), (6, FIG5_K), (8, FIG5_K)):  # Figs. 4–5: safety–efficiency curves
        cells += [cell(CQLLDM(k=k), "sarl", "circle", humans) for k in ks]
        cells += [cell(CQLESMNE(novelty_quantile=q), "sarl", "circle", humans) for q in NOVELTY_QUANTILES]
    unique: dict[str, Cell] = {}
    for c in cells:
        unique.setdefault(c.name, c)
    return list(unique.values())


def table3_cells() -> tuple[Cell, Cell]:
    """Table III: vanilla Att-CQL and Att-CQL-LDM on the same 4-human circle episodes."""
    return cell(CQL(), "sarl", "circle", 4), cell(CQLLDM(k=-0.5), "sarl", "circle", 4)


def quickstart_cells() -> list[Cell]:
    """The quickstart: Att-CQL, Att-CQL-LDM and Force on 4-human circle crossing."""
    return [*table3_cells(), cell(Force(), None, "circle", 4)]


def protocol_cells(protocol: str) -> list[Cell]:
    """The cells of a protocol: ``paper`` or ``quickstart``."""
    if protocol == "paper":
        return paper_cells()
    if protocol == "quickstart":
        return quickstart_cells()
    raise CrowdlensError(f"unknown protocol {protocol!r}; choose paper or quickstart")
