"""Paper-style joint metrics on hand-made numbers."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.markers.metrics import format_table, joint_metrics


def test_metrics_by_hand():
    deg = np.deg2rad
    q_true = deg([[0.0], [10.0], [20.0], [30.0]])
    q_pred = deg([[1.0], [8.0], [20.0], [np.nan]])  # errors 1, 2, 0; one failure
    ee_t = np.zeros((4, 3))
    ee_p = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [np.nan] * 3])
    m = joint_metrics(q_true, q_pred, ee_t, ee_p)
    j = m["joints"][0]
    assert m["failed"] == 1 and m["frames"] == 4
    assert j["mae_deg"] == pytest.approx(1.0)
    assert j["mse_deg2"] == pytest.approx(5.0 / 3.0)
    # R^2 over the successful frames: 1 - 5 / sum((0, 10, 20) - 10)^2 = 1 - 5 / 200
    assert j["r2"] == pytest.approx(1.0 - 5.0 / 200.0)
    assert j["acc5"] == pytest.approx(75.0)  # the failure counts as a miss
    assert m["ee_mean_mm"] == pytest.approx(2.0) and m["ee_std_mm"] == pytest.approx(
        np.std([5, 1, 0])
    )
    text = format_table({"x": m})
    assert "MAE deg" in text and "1/4" in text and "CNN+MLP (paper)" in text


def test_errors_wrap_around_pi():
    m = joint_metrics([[np.pi - 0.01]], [[-np.pi + 0.01]])
    assert m["joints"][0]["mae_deg"] == pytest.approx(np.rad2deg(0.02))


def test_shape_mismatch_is_a_value_error():
    with pytest.raises(ValueError, match="same shape"):
        joint_metrics(np.zeros((3, 2)), np.zeros((3, 3)))
