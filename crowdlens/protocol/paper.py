"""The paper's published numbers (§V-C, Tables I–II, the text on Fig. 3, the captions of Figs. 4–5).

Every number here is copied from the paper, not computed; the report sets ours beside them.
Rows are keyed like the protocol's cells — (method, encoder, scenario, humans, k, LDM variant,
calibrated) with the ``EPISODES_SCHEMA`` vocabulary: ``sarl`` is the paper's attention-based
("Att") encoder, k the LDM threshold coefficient of δ = m + kσ (None without LDM); the paper's
rows are its own LDM (variant ``paper``) at its k, never calibrated. Rates are fractions, RT is in
seconds and CT in milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

from crowdlens.protocol.cells import Key


@dataclass(frozen=True, kw_only=True, slots=True)
class PaperRow:
    """One published table row."""

    label: str
    """The paper's name of the method (e.g. ``Att-CQL-LDM``)."""
    key: Key
    sr: float
    """Success rate."""
    tr: float
    """Timeout rate."""
    cr: float
    """Collision rate."""
    rt: float
    """Mean navigation time of the successful episodes (s)."""
    ct: float
    """Mean computation time per decision (ms)."""


def _key(method: str, encoder: str | None, humans: int = 4, k: float | None = None, scenario: str = "circle") -> Key:
    return (method, encoder, scenario, humans, k, "paper" if method.startswith("cql-ldm") else None, False)


TABLE_I: tuple[PaperRow, ...] = (
    PaperRow(label="Att-CQL", key=_key("cql", "sarl"), sr=0.78, tr=0.02, cr=0.18, rt=13.4, ct=1.3),
    PaperRow(label="Att-CQL-ESM", key=_key("cql-esm", "sarl"), sr=0.85, tr=0.03, cr=0.12, rt=13.17, ct=5.7),
    PaperRow(label="Att-CQL-LDM", key=_key("cql-ldm", "sarl", k=-0.5), sr=0.92, tr=0.03, cr=0.05, rt=14.98, ct=1.8),
    PaperRow(label="Force-based", key=_key("force", None), sr=1.0, tr=0.0, cr=0.0, rt=18.40, ct=0.2),
)
"""Table I: 4-human circle crossing, δ = m − 0.5σ."""

TABLE_II: tuple[PaperRow, ...] = (
    PaperRow(label="GCN-CQL", key=_key("cql", "gcn"), sr=0.33, tr=0.0, cr=0.67, rt=8.32, ct=0.3),
    PaperRow(label="GCN-CQL-LDM (δ = m − 0.5σ)", key=_key("cql-ldm", "gcn", k=-0.5), sr=0.78, tr=0.01, cr=0.21, rt=19.43, ct=0.7),
    PaperRow(label="GCN-CQL-LDM (δ = m − 3.5σ)", key=_key("cql-ldm", "gcn", k=-3.5), sr=0.98, tr=0.01, cr=0.01, rt=18.93, ct=0.7),
)
"""Table II: 4-human circle crossing with the GCN encoder."""

TABLE_I_CR_REDUCTION_TEXT = 0.723
"""§V-C1: "the risk detector-aided system reduced the collision rate by 72.3%" (Table I gives
0.18 → 0.05, i.e. 72.2 %)."""

FIG3_METHODS: tuple[tuple[str, str, str | None, float | None], ...] = (
    ("Att-CQL", "cql", "sarl", None),
    ("Att-CQL-LDM", "cql-ldm", "sarl", -0.5),
    ("Force", "force", None, None),
)
"""Fig. 3 compares these three (label, method, encoder, k) in every setting (δ = m − 0.5σ)."""
FIG3_SCENARIOS: tuple[tuple[str, str], ...] = (
    ("circle", "circle crossing"),
    ("street", "street crossing"),
    ("static", "circle crossing with static humans"),
)
FIG3_HUMANS: tuple[int, ...] = (4, 6, 8)


@dataclass(frozen=True, kw_only=True, slots=True)
class SpeedupClaim:
    """A number the text gives for Fig. 3: Att-CQL-LDM is ``seconds`` quicker than Force."""

    scenario: str
    humans: int
    seconds: float


FIG3_SPEEDUPS: tuple[SpeedupClaim, ...] = (
    SpeedupClaim(scenario="static", humans=6, seconds=0.55),
    SpeedupClaim(scenario="street", humans=4, seconds=3.03),
)
"""§V-C2: "0.55s quicker in 6 human circle crossing with static human scenario and 3.03s quicker
in 4 human street crossing scenario" (RT of Force − RT of Att-CQL-LDM)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class PaperPoint:
    """A (CR, RT) point the paper states in numbers."""

    label: str
    humans: int
    cr: float
    rt: float


TRADEOFF_POINTS: tuple[PaperPoint, ...] = (
    PaperPoint(label="Force (paper, Table I)", humans=4, cr=0.0, rt=18.40),
    PaperPoint(label="Att-CQL (paper, Table I)", humans=4, cr=0.18, rt=13.4),
    PaperPoint(label="Force (paper)", humans=6, cr=0.02, rt=19.93),
    PaperPoint(label="Force (paper)", humans=8, cr=0.04, rt=21.18),
)
"""Stated points of the safety–efficiency plane: Table I at 4 humans, the Fig. 5 caption at 6, 8."""

TRADEOFF_CR_LEVEL = 0.02
"""§V-C3: the ensemble novelty estimator is more efficient when CR > 2 %, the LDM when CR < 2 %."""

TRADEOFF_RANGES: dict[int, str] = {
    4: "δ ∈ [m − 1.5σ, m + σ], novelty threshold ∈ [0.1, 0.5]",
    6: "δ ∈ [m − 1.5σ, m], novelty threshold ∈ [0.0, 0.08]",
    8: "δ ∈ [m − 1.5σ, m], novelty threshold ∈ [0.0, 0.08]",
}
"""The threshold ranges of Fig. 4 (4 humans) and Fig. 5 (6, 8 humans), from their captions."""

TRADEOFF_CLAIMS: dict[int, str] = {
    4: "the ensemble novelty estimator is more efficient when CR > 2 %, the LDM detector when CR < 2 %",
    6: "both detectors saturate at CR = 2 %, the LDM detector with less navigation time",
    8: "the LDM detector reaches a much lower CR at a similar navigation time, and lower still with more time",
}
"""What §V-C3 says each panel shows."""
