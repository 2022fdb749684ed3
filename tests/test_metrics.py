"""companion.metrics on the data a real flight log holds."""

from __future__ import annotations

import numpy as np
import pytest

from companion.metrics import polyline_distance


def test_that_the_cross_track_distance_of_a_truth_gap_is_nan_not_an_error() -> None:
    # A flight whose truth relay stalled has NaN rows; the report's cross-track plot crashed on them once
    # (a completed `companion sim` run exited 1).
    polyline = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [np.nan, np.nan, np.nan], [2.0, 0.0, 1.0]])
    points = np.array([[0.5, 0.1, 1.0], [np.nan, 0.0, 1.0], [1.5, -0.2, 1.0]])
    d = polyline_distance(points, polyline)
    assert d[0] == pytest.approx(0.1) and np.isnan(d[1]) and d[2] == pytest.approx(0.2)
