"""The trade-off figure's point labels: one per point unless it would overprint an earlier one."""

from __future__ import annotations

import numpy as np

from crowdlens.viz.plots import Curve, CurvePoint, TradeoffPanel, tradeoff_figure, uncluttered


def test_a_label_that_would_overprint_an_earlier_one_is_left_out():
    xy = np.array([[0.10, 0.10], [0.15, 0.11], [0.15, 0.30], [0.50, 0.105], [0.12, 0.12]])
    assert uncluttered(xy, min_dx=0.09, min_dy=0.035) == [True, False, True, True, False]
    assert uncluttered(xy, min_dx=0.0, min_dy=0.0) == [True] * 5


def test_the_figure_draws_one_label_per_clear_point():
    crowded = tuple(CurvePoint(label=f"k={k}", cr=0.01, rt=15.0 + 0.01 * k) for k in range(4))
    spread = tuple(CurvePoint(label=f"q={q}", cr=0.1 * q, rt=12.0 + q) for q in range(1, 4))
    panel = TradeoffPanel(
        title="t", curves=(Curve(name="a", color="#000000", points=crowded), Curve(name="b", color="#ff0000", points=spread)), markers=()
    )
    texts = [t.get_text() for t in tradeoff_figure([panel]).axes[0].texts]
    assert texts == ["k=0", "q=1", "q=2", "q=3"]
