"""The Table-4 bench section: conditions, the paper's columns, IoUs (tiny run)."""

from __future__ import annotations

import pytest

from poseflex_classic.flex.eval.table4 import PAPER_TABLE4, TABLE4_CONDITIONS, table4_section


@pytest.mark.slow  # about 20 s: builds skeleton and fit, renders five frames
def test_table4_section_lists_every_condition_and_the_paper():
    text = table4_section(n=1, quick=True, progress=False, track=False)
    for label, _, _ in TABLE4_CONDITIONS:
        assert any(line.startswith(label) for line in text.splitlines()), label
    for col, paper in PAPER_TABLE4.items():
        assert col in text and f"{paper['SimPS'][0]:.2f}" in text and f"{paper['PoseEst'][1]:.2f}" in text
    assert "REAL data" in text and "skeleton (image)" in text and "fit (seg. mask)" in text
    assert "segmentation IoU" in text and "rows called ok" in text


def test_honesty_counts_ok_rows_off_by_more_than_5_deg():
    import numpy as np

    from poseflex_classic.flex.eval.table4 import _honesty

    truth = np.tile([0.6, 0.3, 0.1, 1.0], (4, 1))
    pred = truth.copy()
    pred[1, 1] += np.radians(7.0)  # ok but off
    pred[2, 0] += np.radians(30.0)  # off, and says so
    pred[3] = np.nan  # no pose
    assert _honesty(truth, pred, ["ok", "ok", "poor-fit", "ok"]) == (2, 1)
    assert _honesty(truth, pred, ["uncertain"] * 4) == (0, 0)
