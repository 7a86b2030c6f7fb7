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
    assert "segmentation IoU" in text
