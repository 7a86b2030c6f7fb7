import numpy as np
import pytest

import calib
from calib import Detection, calibrate, flags_for_model, parse_model
from calib._render import projection_difference


@pytest.fixture(scope="module")
def mild_detections(mild_views):
    _camera, board, _, images = mild_views
    return [calib.detect_board(im, board, source=f"v{i}") for i, im in enumerate(images)]


def test_synthetic_recovery_with_model_selection(mild_views, mild_detections):
    camera, board, _, _ = mild_views
    cal = calibrate(mild_detections, board, model="auto", rng=0)
    assert cal.cv_scores and cal.model_name in [name for name, _, _ in cal.cv_scores]
    est = cal.camera
    assert abs(est.fx / camera.fx - 1) < 0.002
    assert abs(est.fy / camera.fy - 1) < 0.002
    assert abs(est.cx - camera.cx) < 1.0 and abs(est.cy - camera.cy) < 1.0
    assert projection_difference(camera, est, central=0.9).max() < 0.3
    # the sigma OpenCV reports must cover the actual focal error within a few sigma
    assert abs(est.fx - camera.fx) < 5 * cal.std["fx"]
    assert not cal.outliers or all(o.kind == "point" for o in cal.outliers)


def test_model_selection_scores_held_out_views_and_prefers_few_terms(mild_views, mild_detections):
    camera, board, _, _ = mild_views
    obj = [d.object_points(board) for d in mild_detections]
    img = [d.uv_px for d in mild_detections]
    model, table = calib.select_model(obj, img, camera.size, rng=0)
    scores = dict((name, cv) for name, cv, _ in table)
    train = dict((name, tr) for name, _, tr in table)
    # training RMS always prefers the richest model; held-out error does not
    assert train["k1,k2,p1,p2,k3,k4,k5,k6"] <= train["k1,k2"] + 1e-9
    assert scores["k1,k2,p1,p2,k3,k4,k5,k6"] > scores["k1,k2"]
    assert len(model) <= 4 and "k4" not in model  # truth is k1, k2


def test_outlier_view_is_flagged_and_dropped(mild_views, mild_detections):
    _camera, board, _, _ = mild_views
    dets = list(mild_detections)
    bad = dets[3]
    rng = np.random.default_rng(0)
    dets[3] = Detection(
        "bad-view",
        True,
        bad.image_size,
        bad.uv_px + rng.normal(0, 1.5, bad.uv_px.shape),
        bad.ids,
        bad.detector,
    )
    cal = calibrate(dets, board)
    assert any(o.kind == "view" and o.source == "bad-view" for o in cal.outliers)
    assert cal.worst_view.source == "bad-view"
    dropped = calibrate(dets, board, drop_outliers=True)
    assert "bad-view" not in [v.source for v in dropped.views]
    assert any(s == "bad-view" and r.startswith("outlier") for s, r in dropped.rejected)
    assert dropped.rms_px < cal.rms_px


def test_point_outlier_is_named_with_its_corner(mild_views, mild_detections):
    _camera, board, _, _ = mild_views
    dets = list(mild_detections)
    d = dets[5]
    uv = d.uv_px.copy()
    uv[7] += [3.0, -2.0]
    dets[5] = Detection("moved", True, d.image_size, uv, d.ids, d.detector)
    cal = calibrate(dets, board)
    pts = [o for o in cal.outliers if o.kind == "point" and o.source == "moved"]
    ids = [o.corner_id for o in pts]
    assert int(d.ids[7]) in ids and len(ids) <= 2  # the pose fit may drag one neighbour out too
    assert not any(o.kind == "view" and o.source == "moved" for o in cal.outliers)


def test_release_object_runs_and_returns_board_points(mild_views, mild_detections):
    camera, board, _, _ = mild_views
    cal = calibrate(mild_detections[:8], board, release_object=True)
    assert cal.object_points_mm.shape == (board.n_corners, 3)
    assert np.abs(cal.object_points_mm - board.object_points()).max() < 1.0
    assert abs(cal.camera.fx / camera.fx - 1) < 0.01


def test_too_few_views_and_wrong_board_are_clear_errors(mild_views, mild_detections):
    _camera, board, _, images = mild_views
    with pytest.raises(ValueError, match="too few usable views: 2 of 2"):
        calibrate(mild_detections[:2], board)
    wrong = calib.parse_board("chessboard:8x5:14")
    dets = [calib.detect_board(im, wrong) for im in images[:3]]
    with pytest.raises(
        ValueError, match=r"board not found in any of 3 readable images.*inner corners"
    ):
        calibrate(dets, wrong)


def test_flags_and_model_parsing():
    assert flags_for_model(parse_model("k1,k2,p1,p2")) == 14464
    assert flags_for_model(parse_model("opencv")) == 0
    assert parse_model("rational") == ("k1", "k2", "p", "k3", "k4", "k5", "k6")
    with pytest.raises(ValueError, match="model: unknown distortion term 'k9'"):
        parse_model("k1,k9")


def test_plausibility_warns_about_off_centre_and_folding_lens():
    from poseflex_classic.camera import Camera

    cam = Camera(
        np.array([[500.0, 0, 20.0], [0, 400.0, 240.0], [0, 0, 1]]), (0, 0, 0, 0, 0), 640, 480
    )
    w = calib.plausibility_warnings(cam)
    assert any("principal point" in s for s in w) and any("fx/fy" in s for s in w)
    folding = Camera.from_focal(300.0, 640, 480, dist=(-0.5, 0, 0, 0, 0))
    assert any("folds back" in s for s in calib.plausibility_warnings(folding))
    assert calib.plausibility_warnings(Camera.from_focal(500.0, 640, 480)) == []


def test_model_selection_beats_all_free_on_a_strongly_distorted_lens():
    from calib._render import random_board_poses, render_board_view
    from poseflex_classic.camera import Camera

    cam = Camera.from_focal(230.0, 320, 240, dist=(-0.30, 0.09, 0, 0, -0.012))
    board = calib.parse_board("chessboard:6x4:12")
    poses = random_board_poses(cam, board, 20, rng=1, tilt=0.5, fill=0.5, spread=0.9)
    dets = [
        calib.detect_board(render_board_view(cam, board, T, rng=i, noise_sigma=1.0), board)
        for i, T in enumerate(poses)
    ]
    free = calibrate(dets, board, model="rational")
    auto = calibrate(dets, board, model="auto", rng=0)
    e_free = projection_difference(cam, free.camera).max()
    e_auto = projection_difference(cam, auto.camera).max()
    assert "k4" not in auto.model
    assert e_auto < e_free
