"""Which cells the paper's protocol (§V) evaluates, as typed method specs.

A *cell* is one evaluation run: a method with its parameters and models on one scenario and
crowd size. ``crowdlens reproduce`` evaluates every cell into ``<out>/eval/<cell.name>/``;
``crowdlens report`` reads the same list to lay out the paper's tables and figures, marking the
cells it does not find.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from crowdlens.config import Scenario
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CQL, CQLESM, CQLESMNE, CQLLDM, CQLLDMFilter, Force, MethodSpec

SCENARIOS: tuple[Scenario, ...] = ("circle", "street", "static")
HUMAN_COUNTS = (4, 6, 8)
FIG4_K = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0)
"""Fig. 4: δ = m + kσ over k ∈ [−1.5, 1] at 4 humans."""
FIG5_K = (-1.5, -1.0, -0.5, 0.0)
"""Fig. 5: k ∈ [−1.5, 0] at 6 and 8 humans."""
DEFAULT_LDM_K = (1.0, 1.25, 1.5, 1.75, 2.0, 2.5)
"""The default LDM's curve (gate and filter) at 4, 6 and 8 humans: δ = m + kσ with m, σ of E as in
the paper. The data backup puts G on another scale than the paper's max backup; the calibration
curves of ``reports/calibration/ldm_variants.md`` (episodes from seed 200000) place the
decisions between k ≈ 1.4 and 2.1, which this grid spans. Steps of 0.25 in [1, 2]: on calibration
episodes (``reports/calibration/ldm_k_grid.md``) the collision rate at 8 humans goes from 1 % to
2.4 % between k = 1.25 and 1.5, and 0.5 steps left no point between Force's CR and Force's CR + 1
point but the slow k = 1.0."""
NOVELTY_QUANTILES = (0.5, 0.75, 0.9, 0.95, 0.99)
"""ESM-NE thresholds as quantiles of the ensemble's novelty on the training states.

The paper sweeps absolute thresholds ([0.1, 0.5] in Fig. 4, [0, 0.08] in Fig. 5) whose scale
depends on its Q-networks; quantiles of the training-data novelty (ThriftyDAgger's
calibration) carry over to any ensemble. The absolute value of each cell is recorded in its
tables (``novelty_threshold``).
"""

LDMVariant = Literal["default", "paper"]
"""The LDM a cell's detector uses: ``default`` (``PipelineConfig.ldm``: the defaults chosen on
calibration seeds) or ``paper`` (``PipelineConfig.paper_ldm``: the paper's backup, eq. 11)."""
LDM_VARIANTS: tuple[LDMVariant, ...] = typing.get_args(LDMVariant)

Key = tuple[str, str | None, str, int, float | None, LDMVariant | None, bool]
"""(method, encoder, scenario, humans, k, LDM variant, calibrated) of one evaluated configuration."""


@dataclass(frozen=True, slots=True)
class Cell:
    """One evaluation run of the protocol.

    Attributes:
        name: directory name under ``eval/``.
        method: the method and its parameters.
        encoder: the policies' encoder (``sarl``, ``gcn``), None for rule-based methods.
        scenario: ``circle``, ``street`` or ``static``.
        humans: crowd size.
        ldm: the LDM variant of a method with an LDM, None without one.
        calibrated: the threshold is the one ``crowdlens calibrate`` chose for the training
            seed's models (``models/s<seed>/calibration/``), not the spec's k or quantile.
    """

    name: str
    method: MethodSpec
    encoder: str | None
    scenario: Scenario
    humans: int
    ldm: LDMVariant | None = None
    calibrated: bool = False

    @property
    def k(self) -> float | None:
        """The LDM threshold coefficient, None without LDM or with a calibrated δ."""
        return self.method.k if isinstance(self.method, CQLLDM) and not self.calibrated else None

    @property
    def novelty_quantile(self) -> float | None:
        """The ESM-NE threshold quantile, None without the novelty gate."""
        return self.method.novelty_quantile if isinstance(self.method, CQLESMNE) and not self.calibrated else None

    @property
    def key(self) -> Key:
        return (self.method.name, self.encoder, self.scenario, self.humans, self.k, self.ldm, self.calibrated)


def k_text(k: float) -> str:
    """A signed k with one decimal, or two where one would round it: ``+1.0``, ``-0.5``, ``+1.25``."""
    return f"{k:+.1f}" if round(k, 1) == k else f"{k:+.2f}"


def cell(
    method: MethodSpec,
    encoder: str | None,
    scenario: Scenario,
    humans: int,
    *,
    ldm: LDMVariant = "default",
    calibrated: bool = False,
) -> Cell:
    """A cell named ``[<encoder>-]<method>_<scenario><humans>[_<ldm>][_k<k>|_q<quantile>|_cal]``.

    ``ldm`` applies to methods with an LDM only; ``calibrated`` to methods with a threshold.
    """
    parts = [method.name if encoder is None else f"{encoder}-{method.name}", f"{scenario}{humans}"]
    with_ldm = "ldm" in method.needs
    if with_ldm:
        parts.append(ldm)
    if calibrated:
        if not isinstance(method, (CQLLDM, CQLESMNE)):
            raise ValueError(f"{method.name} has no threshold to calibrate")
        parts.append("cal")
    elif isinstance(method, CQLLDM):
        parts.append(f"k{k_text(method.k)}")
    elif isinstance(method, CQLESMNE):
        parts.append(f"q{method.novelty_quantile:.2f}")
    return Cell("_".join(parts), method, encoder, scenario, humans, ldm if with_ldm else None, calibrated)


def detector_cells(humans: int) -> list[Cell]:
    """The default detectors at their calibrated thresholds, and the paper's LDM calibrated alike (the ablation)."""
    return [
        cell(CQLLDM(), "sarl", "circle", humans, calibrated=True),
        cell(CQLLDMFilter(), "sarl", "circle", humans, calibrated=True),
        cell(CQLESMNE(), "sarl", "circle", humans, calibrated=True),
        cell(CQLLDM(), "sarl", "circle", humans, ldm="paper", calibrated=True),
    ]


def table_cells() -> list[Cell]:
    """The cells of Tables I and II (4-human circle crossing), the only ones whose CT the report shows."""
    return [
        # Table I: the paper's setting (its LDM at δ = m − 0.5σ) and the defaults
        cell(CQL(), "sarl", "circle", 4),
        cell(CQLESM(), "sarl", "circle", 4),
        cell(CQLLDM(k=-0.5), "sarl", "circle", 4, ldm="paper"),
        cell(Force(), None, "circle", 4),
        *[c for c in detector_cells(4) if c.ldm != "paper"],  # the paper's LDM calibrated is the ablation's
        # Table II (GCN encoder)
        cell(CQL(), "gcn", "circle", 4),
        cell(CQLLDM(k=-0.5), "gcn", "circle", 4, ldm="paper"),
        cell(CQLLDM(k=-3.5), "gcn", "circle", 4, ldm="paper"),
        cell(CQLLDM(), "gcn", "circle", 4, calibrated=True),
    ]


def paper_cells() -> list[Cell]:
    """Every cell of Tables I–II and Figs. 3–5 (duplicates removed, in a stable order)."""
    cells = table_cells()
    for scenario in SCENARIOS:  # Fig. 3: the 9 settings, with the default detector
        for humans in HUMAN_COUNTS:
            cells += [
                cell(CQL(), "sarl", scenario, humans),
                cell(CQLLDM(), "sarl", scenario, humans, calibrated=True),
                cell(Force(), None, scenario, humans),
            ]
    for humans, ks in ((4, FIG4_K), (6, FIG5_K), (8, FIG5_K)):  # Figs. 4–5: safety–efficiency curves
        cells += [cell(CQLLDM(k=k), "sarl", "circle", humans, ldm="paper") for k in ks]
        cells += [cell(CQLESMNE(novelty_quantile=q), "sarl", "circle", humans) for q in NOVELTY_QUANTILES]
        cells += [cell(spec(k=k), "sarl", "circle", humans) for spec in (CQLLDM, CQLLDMFilter) for k in DEFAULT_LDM_K]
        cells += detector_cells(humans)
    unique: dict[str, Cell] = {}
    for c in cells:
        unique.setdefault(c.name, c)
    return list(unique.values())


def table3_cells() -> tuple[Cell, Cell]:
    """Table III: vanilla Att-CQL and Att-CQL-LDM (the default detector) on the same 4-human circle episodes."""
    return cell(CQL(), "sarl", "circle", 4), cell(CQLLDM(), "sarl", "circle", 4, calibrated=True)


def quickstart_cells() -> list[Cell]:
    """The quickstart: Att-CQL, Att-CQL-LDM (the default detector) and Force on 4-human circle crossing."""
    return [*table3_cells(), cell(Force(), None, "circle", 4)]


def protocol_cells(protocol: str) -> list[Cell]:
    """The cells of a protocol: ``paper`` or ``quickstart``."""
    if protocol == "paper":
        return paper_cells()
    if protocol == "quickstart":
        return quickstart_cells()
    raise CrowdlensError(f"unknown protocol {protocol!r}; choose paper or quickstart")
