import numpy as np
import pytest

import calib
from calib._render import projection_difference, random_board_poses, render_board_view
from poseflex_classic.camera import Camera, project_points


def test_rendered_corners_are_detected_where_the_camera_projects_them(mild_views):
    camera, board, poses, images = mild_views
    errs = []
    for T, img in zip(poses[:6], images[:6], strict=True):
        det = calib.detect_board(img, board, detector="classic")
        assert det.ok
        uv = project_points(camera, board.object_points(), T)
        e = np.linalg.norm(det.uv_px - uv, axis=1)
        e_flip = np.linalg.norm(det.uv_px[::-1] - uv, axis=1)  # a 7x5 board is 180-degree symmetric
        errs.append(min(e, e_flip, key=np.mean))
    errs = np.concatenate(errs)
    # cornerSubPix on a blurred, noisy, anti-aliased image: a few hundredths of a pixel.
    assert np.sqrt(np.mean(errs**2)) < 0.15
    assert errs.max() < 0.6


def test_render_is_deterministic_given_rng_and_noise_changes_it():
    cam = Camera.from_focal(80.0, 64, 48)
    b = calib.parse_board("chessboard:4x3:10")
    T = np.eye(4)
    T[:3, 3] = [-15.0, -10.0, 100.0]
    a = render_board_view(cam, b, T, rng=3)
    assert np.array_equal(a, render_board_view(cam, b, T, rng=3))
    assert not np.array_equal(a, render_board_view(cam, b, T, rng=4))
    flat = render_board_view(cam, b, T, noise_sigma=0, blur_sigma=0, supersample=1)
    assert set(np.unique(flat)) <= {30, 110, 225}


def test_charuco_render_is_detected():
    cam = Camera.from_focal(300.0, 320, 240)
    b = calib.parse_board("charuco:5x7:20:14:DICT_6X6_250")
    (T,) = random_board_poses(cam, b, 1, rng=0, tilt=0.3, fill=0.5)
    det = calib.detect_board(render_board_view(cam, b, T, rng=0), b)
    assert det.ok and det.n >= 12  # small markers (about 3 px per bit): not all are decoded
    uv = project_points(cam, det.object_points(b), T)
    assert np.median(np.linalg.norm(det.uv_px - uv, axis=1)) < 0.3


def test_projection_difference_is_zero_for_the_same_camera_and_sees_a_k1_change():
    cam = Camera.from_focal(200.0, 320, 240, dist=(-0.2, 0.05, 0, 0, 0))
    assert projection_difference(cam, cam).max() < 1e-6
    other = cam.replace(dist=np.array([-0.21, 0.05, 0, 0, 0]))
    assert projection_difference(cam, other).max() > 0.1


def test_render_rejects_bad_arguments():
    cam = Camera.from_focal(80.0, 64, 48)
    b = calib.parse_board("chessboard:4x3:10")
    with pytest.raises(ValueError, match="supersample"):
        render_board_view(cam, b, np.eye(4), supersample=0)
    with pytest.raises(ValueError, match="T_cam_board"):
        render_board_view(cam, b, np.eye(3))
