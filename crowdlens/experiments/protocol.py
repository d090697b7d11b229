"""The paper's experimental protocol (§V) as data: which models to train, which cells to evaluate.

A *cell* is one evaluation run: a method with its models and parameters on one scenario and
crowd size. ``crowdlens reproduce`` evaluates every cell into ``<out>/eval/<cell.name>/``;
``crowdlens report`` reads the same list to lay out the paper's tables and figures, marking
the cells it does not find.
"""

from __future__ import annotations

from crowdlens.eval.cells import Cell

SCENARIOS = ("circle", "street", "static")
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


def _cell(method: str, encoder: str | None, scenario: str, humans: int, k: float | None = None, q: float | None = None) -> Cell:
    parts = [method if encoder is None else f"{encoder}-{method}", f"{scenario}{humans}"]
    if k is not None:
        parts.append(f"k{k:+.1f}")
    if q is not None:
        parts.append(f"q{q:.2f}")
    return Cell("_".join(parts), method, encoder, scenario, humans, k, q)


def paper_cells() -> list[Cell]:
    """Every cell of Tables I–II and Figs. 3–5 (duplicates removed, in a stable order)."""
    cells: list[Cell] = [
        # Table I (4-human circle crossing, δ = m − 0.5σ)
        _cell("cql", "sarl", "circle", 4),
        _cell("cql-esm", "sarl", "circle", 4),
        _cell("cql-ldm", "sarl", "circle", 4, k=-0.5),
        _cell("force", None, "circle", 4),
        # Table II (GCN encoder)
        _cell("cql", "gcn", "circle", 4),
        _cell("cql-ldm", "gcn", "circle", 4, k=-0.5),
        _cell("cql-ldm", "gcn", "circle", 4, k=-3.5),
    ]
    for scenario in SCENARIOS:  # Fig. 3: the 9 settings
        for humans in HUMAN_COUNTS:
            cells += [
                _cell("cql", "sarl", scenario, humans),
                _cell("cql-ldm", "sarl", scenario, humans, k=-0.5),
                _cell("force", None, scenario, humans),
            ]
    for humans, ks in ((4, FIG4_K), (6, FIG5_K), (8, FIG5_K)):  # Figs. 4–5: safety–efficiency curves
        cells += [_cell("cql-ldm", "sarl", "circle", humans, k=k) for k in ks]
        cells += [_cell("cql-esm-ne", "sarl", "circle", humans, q=q) for q in NOVELTY_QUANTILES]
    unique: dict[str, Cell] = {}
    for cell in cells:
        unique.setdefault(cell.name, cell)
    return list(unique.values())


def table3_cells() -> tuple[Cell, Cell]:
    """Table III: vanilla Att-CQL and Att-CQL-LDM on the same 4-human circle episodes."""
    return _cell("cql", "sarl", "circle", 4), _cell("cql-ldm", "sarl", "circle", 4, k=-0.5)
