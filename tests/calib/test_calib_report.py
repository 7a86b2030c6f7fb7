import numpy as np

import calib
from calib import format_report, grid_coverage, plot_report, view_params


def test_report_names_the_worst_view_and_coverage(mild_views, tmp_path):
    _camera, board, _, images = mild_views
    dets = [calib.detect_board(im, board, source=f"v{i}") for i, im in enumerate(images[:8])]
    dets.append(
        calib.Detection(
            "missing.png", False, None, np.zeros((0, 2)), np.zeros(0, int), reason="unreadable"
        )
    )
    cal = calib.calibrate(dets, board)
    text = format_report(cal)
    worst = cal.worst_view.source
    assert f"{worst}  <- worst" in text
    assert "fx  =" in text and "+-" in text
    assert "missing.png: unreadable" in text
    assert "coverage: corners in" in text and "ROS coverage" in text
    assert "projection uncertainty (one sigma" in text and "next view: board centre at" in text
    paths = plot_report(cal, tmp_path)
    assert [p.name for p in paths] == [
        "calib_view_errors.png",
        "calib_residuals.png",
        "calib_coverage.png",
        "calib_uncertainty.png",
    ]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_grid_coverage_counts_corners_per_cell():
    counts = grid_coverage(np.array([[1.0, 1.0], [2.0, 2.0], [99.0, 49.0]]), (100, 50), (2, 1))
    assert counts.tolist() == [[2, 1]]


def test_view_params_of_a_centred_fronto_parallel_board():
    q = np.array([[40.0, 30.0], [60.0, 30.0], [60.0, 50.0], [40.0, 50.0]])
    p = view_params(q, (100, 80))
    assert abs(p["X"] - 0.5) < 1e-9 and abs(p["Y"] - 0.5) < 1e-9
    assert abs(p["size"] - np.sqrt(400 / 8000)) < 1e-9 and p["skew"] < 1e-9
