import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from poseflex_classic.flex.eval.metrics import (
    flex_errors_deg,
    format_flex_table,
    format_side_by_side,
    stats_to_json,
    summarize_flex,
)
from poseflex_classic.flex.model.arm import PCCPose

angle = st.floats(-2.0, 2.0)


@given(st.tuples(angle.filter(lambda x: abs(x) > 1e-3), angle, st.floats(-0.5, 0.5), st.floats(-3.1, 3.1)))
def test_equivalent_pose_has_zero_error(q):
    p = PCCPose.from_array(q)
    err = flex_errors_deg([p.as_array()], [p.equivalent().as_array()])
    np.testing.assert_allclose(err, 0.0, atol=1e-9)


def test_roll_error_is_circular():
    err = flex_errors_deg([[0.5, 0.2, 0.0, np.radians(179.0)]], [[0.5, 0.2, 0.0, np.radians(-179.0)]])
    assert err[0, 3] == pytest.approx(2.0)


def test_straight_arm_roll_left_out():
    t = [[0.0, 0.0, 0.1, 1.0], [0.3, 0.0, 0.1, 1.0]]
    p = [[0.0, 0.0, 0.1, -2.0], [0.3, 0.0, 0.1, 1.0 + np.radians(3)]]
    err = flex_errors_deg(t, p)
    assert np.isnan(err[0, 3]) and err[1, 3] == pytest.approx(3.0)
    stats = summarize_flex(t, p)
    assert stats[3].frames == 1 and stats[3].acc5 == 100.0 and stats[0].frames == 2


def test_failed_frames_count_as_failures():
    t = np.tile([0.5, 0.2, 0.0, 1.0], (4, 1))
    p = t.copy()
    p[1] += [np.radians(7), 0, 0, 0]
    p[3] = np.nan
    s = summarize_flex(t, p)[0]
    assert s.failed == 1 and s.frames == 4
    assert s.acc5 == pytest.approx(50.0) and s.acc10 == pytest.approx(75.0)
    assert s.mean_deg == pytest.approx(7.0 / 3) and s.median_deg == pytest.approx(0.0)


def test_tables_and_json_show_the_figures():
    t = np.tile([0.5, 0.2, 0.0, 1.0], (2, 1))
    p = t + np.radians([[1, 2, 3, 4], [1, 2, 3, 4]])
    stats = summarize_flex(t, p)
    table = format_flex_table(stats, title="demo")
    assert "alpha" in table and "delta" in table and "4.00" in table and "failed: 0" in table
    side = format_side_by_side({"a": stats, "b": stats}, extra={"ms/frame": {"a": "1.0", "b": "2.0"}})
    assert "beta" in side and "Acc10" in side and "ms/frame" in side and "0 / 2" in side
    doc = json.loads(stats_to_json(stats, method="x"))
    assert doc["parameters"][2]["mean_deg"] == pytest.approx(3.0)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shape"):
        flex_errors_deg([[0, 0, 0, 0]], [[0, 0, 0]])
