"""Axis limits of the learning-curve figures: a success-rate panel zooms on small rates."""

from __future__ import annotations

import pytest
from matplotlib.figure import Figure

from sb3_diskill.plots.learning_curves import _rate_limits


def test_success_panel_zooms_on_small_rates():
    fig = Figure()
    ax = fig.subplots()
    ax.plot([0, 1, 2], [0.0, 0.03, 0.1])
    bottom, top = _rate_limits(ax)
    assert bottom < 0 and top == pytest.approx(0.105)
    ax = fig.add_subplot(2, 1, 2)
    ax.plot([0, 1], [0.0, 0.0])
    assert _rate_limits(ax)[1] == pytest.approx(0.0525)
    ax.plot([0, 1], [0.5, 3.0])
    assert _rate_limits(ax)[1] == pytest.approx(1.05)
