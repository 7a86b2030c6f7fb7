"""Projection uncertainty, the next view and lens comparison, on synthetic corners with known noise."""

import numpy as np
import pytest

import calib
from calib import Detection, calibrate
from calib._render import PLACEABLE, board_inside, placeable_board_poses, random_board_poses
from calib._uncertainty import _max_sigma, _projection_jacobian, _view_information, image_grid
from poseflex_classic.camera import Camera, project_points

# a strongly distorted lens, boards kept to the middle of the image: poor corner coverage
STRONG = Camera.from_focal(300.0, 400, 300, dist=(-0.32, 0.12, 0.001, -0.001, -0.02), name="strong")
BOARD = calib.parse_board("chessboard:7x5:12")


def _detections(camera, board, poses, noise_px, rng):
    rng = np.random.default_rng(rng)
    obj = board.object_points()
    out = []
    for i, T in enumerate(poses):
        uv = project_points(camera, obj, T) + rng.normal(0.0, noise_px, (obj.shape[0], 2))
        out.append(Detection(f"v{i}", True, camera.size, uv, np.arange(obj.shape[0]), "synthetic"))
    return out


@pytest.fixture(scope="module")
def poses():
    return random_board_poses(STRONG, BOARD, 10, rng=3, tilt=0.5, fill=0.45, spread=0.45)


def test_covariance_diagonal_is_opencvs_and_scales_with_the_noise(poses):
    cal = calibrate(_detections(STRONG, BOARD, poses, 0.1, rng=0), BOARD)
    cov = cal.covariance
    assert cov.names == ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    # OpenCV's stdDeviationsIntrinsics is the diagonal of the same (J^T J)^-1, poses included
    for name, s in cal.std.items():
        assert abs(cov.std[name] / s - 1) < 1e-3, name
    assert abs(cov.noise_px / 0.1 - 1) < 0.1  # measured from the residuals, 700 corners
    assert np.allclose(cov.cov, cov.cov.T) and np.all(np.linalg.eigvalsh(cov.cov) > 0)
    umap = calib.projection_uncertainty(cal)
    assert umap.sigma_px.shape == (30, 40) and umap.rows().shape == (1200, 3)
    # the linear model: a tenth of the noise, a tenth of the sigma (same poses, same draw) where
    # the corners are; in the uncovered image corners the sigma also depends on the estimate
    # itself (the ray behind a pixel there moves with k3), so only the middle is compared
    cal01 = calibrate(_detections(STRONG, BOARD, poses, 0.01, rng=0), BOARD)
    for name, sd in cov.std.items():
        assert abs(cal01.covariance.std[name] * 10 / sd - 1) < 0.1, name
    ratio = calib.projection_uncertainty(cal01).sigma_px[10:20, 13:27] / umap.sigma_px[10:20, 13:27]
    assert np.all(np.abs(ratio * 10 - 1) < 0.05)


def test_fixed_aspect_ratio_frees_one_focal_length(poses):
    import cv2

    cal = calibrate(_detections(STRONG, BOARD, poses, 0.1, rng=1), BOARD, extra_flags=cv2.CALIB_FIX_ASPECT_RATIO)
    assert cal.covariance.names[0] == "f" and "fy" not in cal.covariance.names
    # OpenCV solves for fy with fx tied to it (and reports fx's sigma as 0); fx/fy is 1 here
    assert abs(cal.covariance.std["f"] / cal.std["fy"] - 1) < 2e-3


def test_true_displacement_is_within_the_reported_sigma_as_often_as_a_gaussian_is(poses):
    """Monte Carlo over corner noise: the camera frame fixed, true minus estimated projection."""
    inside3, mahal = [], []
    for trial in range(30):
        cal = calibrate(_detections(STRONG, BOARD, poses, 0.1, rng=100 + trial), BOARD)
        umap = calib.projection_uncertainty(cal)
        xx, yy = np.meshgrid(umap.x_px, umap.y_px)
        uv = np.stack([xx.ravel(), yy.ravel()], axis=1)
        d = calib.lens_displacement(cal.camera, STRONG, uv)
        inside3.append(np.mean(np.linalg.norm(d, axis=1) <= 3 * umap.sigma_px.ravel()))
        C = umap.cov_px2.reshape(-1, 2, 2)
        m2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(C), d)
        mahal.append(np.mean(m2 <= 5.991))  # chi-square, 2 dof, 95 %
    # 30 trials: the fractions' sampling error is about 4 points
    assert np.mean(inside3) >= 0.95
    assert 0.85 <= np.mean(mahal) <= 1.0


def test_a_new_views_information_adds_to_the_schur_complement(poses):
    """Noise-free corners: the solution is the truth, so the Jacobians are the same."""
    exact = _detections(STRONG, BOARD, poses, 0.0, rng=0)
    few = calibrate(exact[:7], BOARD)
    more = calibrate(exact[:8], BOARD)
    v = more.views[7]
    extra = _view_information(few.camera, BOARD.object_points(), v.rvec, v.tvec, few.covariance.basis)
    S = few.covariance.information + extra
    assert np.allclose(S, more.covariance.information, rtol=1e-5, atol=1e-9 * np.abs(S).max())


def test_the_suggested_view_beats_random_views_and_helps_for_real(poses):
    noisy = _detections(STRONG, BOARD, poses[:8], 0.1, rng=7)
    cal = calibrate(noisy, BOARD)
    sugg = calib.suggest_next_view(cal)
    assert sugg is not None and sugg.predicted_max_sigma_px < sugg.max_sigma_px
    assert "tilted" in sugg.describe() and "away" in sugg.describe()
    # random views from the same space the search looks in, each placed inside the true image
    random_views = placeable_board_poses(STRONG, BOARD, 20, rng=11)
    assert all(board_inside(STRONG, BOARD, T) for T in random_views)
    assert sugg.predicted_max_sigma_px < calib.predicted_max_sigma(cal, random_views).min()
    assert abs(sugg.tilt_x) <= PLACEABLE["tilt"] and abs(sugg.tilt_y) <= PLACEABLE["tilt"]
    assert PLACEABLE["fill"][0] <= sugg.fill <= PLACEABLE["fill"][1] and abs(sugg.spin) <= PLACEABLE["spin"]

    # take each view with the true lens and the same noise, and solve again
    def after(T, seed):
        added = calibrate(noisy + _detections(STRONG, BOARD, [T], 0.1, rng=seed), BOARD)
        return calib.projection_uncertainty(added).max_sigma_px

    got = after(sugg.T_cam_board, 8)
    assert got < 0.5 * sugg.max_sigma_px
    assert got < min(after(T, 20 + i) for i, T in enumerate(random_views))


def test_a_start_that_folds_inside_the_image_is_planned_with_a_tamer_lens():
    """Six centred views: the estimated polynomial folds back inside the image (no ray reaches
    its outer part). The search plans with the views solved again without k3, a lens that maps
    the whole image and is nearer the truth; the board stays inside that lens's valid radius and
    inside the true image."""
    from calib._render import _squares_outline
    from calib._uncertainty import _folds_inside, _planning_calibration

    start = random_board_poses(STRONG, BOARD, 6, rng=22, tilt=0.5, fill=0.45, spread=0.35)
    cal = calibrate(_detections(STRONG, BOARD, start, 0.1, rng=1022), BOARD)
    assert not np.all(np.isfinite(calib.projection_uncertainty(cal).sigma_px))  # folds in the image
    assert _folds_inside(cal.camera) and not _folds_inside(STRONG)
    plan, replanned = _planning_calibration(cal, cal.covariance)
    assert replanned and not _folds_inside(plan.camera) and plan.camera.dist[4] == 0.0
    assert plan.flags == cal.flags and len(plan.views) == len(cal.views)
    xs, ys = image_grid(STRONG.size, (20, 15))
    uv = np.stack([a.ravel() for a in np.meshgrid(xs, ys)], axis=1)
    d_plan = np.linalg.norm(calib.lens_displacement(STRONG, plan.camera, uv), axis=1)
    d_est = np.linalg.norm(calib.lens_displacement(STRONG, cal.camera, uv), axis=1)
    assert np.all(np.isfinite(d_plan)) and np.nanmax(d_plan) < np.nanmax(np.where(np.isfinite(d_est), d_est, np.nan))

    for plan_lens, camera in ((True, plan.camera), (False, cal.camera)):
        T = calib.suggest_next_view(cal, plan_lens=plan_lens).T_cam_board
        pc = _squares_outline(BOARD) @ T[:3, :3].T + T[:3, 3]
        assert np.linalg.norm(pc[:, :2] / pc[:, 2:], axis=1).max() <= camera.max_valid_radius()
        assert board_inside(STRONG, BOARD, T, margin_px=0.0)
    # boards out to the corners determine k3 (3 sigma): the search plans with the lens itself
    spread = random_board_poses(STRONG, BOARD, 16, rng=5, spread=0.8)
    good = calibrate(_detections(STRONG, BOARD, spread, 0.02, rng=5), BOARD)
    assert _planning_calibration(good, good.covariance) == (good, False)
    assert _planning_calibration(good, good.covariance, k3_sigma=4.0)[1]


def test_batched_prediction_is_the_one_by_one_covariance_update(poses):
    import cv2

    cal = calibrate(_detections(STRONG, BOARD, poses[:8], 0.1, rng=5), BOARD)
    cov, cam = cal.covariance, cal.camera
    views = placeable_board_poses(STRONG, BOARD, 6, rng=2)
    xs, ys = image_grid(cam.size, (40, 30))
    xx, yy = np.meshgrid(xs, ys)
    G = _projection_jacobian(cam, np.stack([xx.ravel(), yy.ravel()], axis=1), cov.basis, clamp=True)
    one = []
    for T in views:
        rvec = cv2.Rodrigues(T[:3, :3])[0].ravel()
        extra = _view_information(cam, BOARD.object_points(), rvec, T[:3, 3], cov.basis)
        one.append(_max_sigma(G, cov.with_information(extra).cov))
    assert np.allclose(calib.predicted_max_sigma(cal, views), one, rtol=1e-8)


def test_uncertain_region_is_named_in_warnings_and_camera_file(poses, tmp_path):
    dets = _detections(STRONG, BOARD, poses[:6], 0.1, rng=2)
    cal = calibrate(dets, BOARD, uncertainty_threshold_px=0.02)
    region = calib.uncertain_region(calib.projection_uncertainty(cal), 0.02)
    assert region and region.central_fraction > 0
    assert any(w.startswith("projection uncertainty: sigma > 0.02 px") for w in cal.warnings)
    out = calib.write_calibration(tmp_path / "c.yaml", cal)
    text = out.read_text()
    assert "# uncertain_region: sigma > 0.02 px" in text and "# uncertainty_warning:" in text
    loose = calibrate(dets, BOARD, uncertainty_threshold_px=100.0)
    assert not any("projection uncertainty" in w for w in loose.warnings)
    with pytest.raises(ValueError, match="uncertainty_threshold_px"):
        calibrate(dets, BOARD, uncertainty_threshold_px=0.0)


def test_report_shows_the_grid_and_suggests_charuco_for_uncovered_corners(poses):
    cal = calibrate(_detections(STRONG, BOARD, poses[:6], 0.1, rng=4), BOARD)
    assert calib.corner_cell_gaps(cal) == ["top-left", "top-right", "bottom-left", "bottom-right"]
    text = calib.format_report(cal, next_view=False)
    assert "at the centres of a 8x6 grid" in text and "next view" not in text
    assert "a ChArUco board is detected in part" in text and "--board charuco:8x6:12:9:" in text


def test_camera_difference_is_zero_for_one_lens_and_a_shift_for_a_moved_centre():
    d0 = calib.camera_difference(STRONG, STRONG)
    assert d0.max_px < 1e-6
    moved = STRONG.replace(K=STRONG.K + np.array([[0, 0, 0.7], [0, 0, -0.2], [0, 0, 0]]))
    d = calib.camera_difference(STRONG, moved, grid=(20, 15))
    assert d.displacement_px.shape == (15, 20, 2)
    assert np.allclose(d.displacement_px, [0.7, -0.2], atol=1e-6)
    assert abs(d.p95_px - np.hypot(0.7, 0.2)) < 1e-6
    with pytest.raises(ValueError, match="camera_b: image size"):
        calib.camera_difference(STRONG, Camera.from_focal(300.0, 320, 240))
