"""Tests of the silhouette fit (method ``fit``): symbolic model, round trips, failures."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poseflex_classic.camera import project_points
from poseflex_classic.estimators import FlexFrame, available, get_flex
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.fit.casadi_model import build_silhouette_model
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator
from poseflex_classic.flex.mask import clean_mask, mask_signed_distance, smooth_distance
from poseflex_classic.flex.model.arm import PCCPose, arm_frames
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask

SCENE = default_scene()
H, W = SCENE.camera.shape
# well-conditioned poses of G3's range (moderate bends, the bend plane not edge-on)
POSES = [
    PCCPose((0.78, -0.35), -0.24, -0.76),
    PCCPose((0.63, 0.14), 0.16, -2.08),
    PCCPose((0.91, 0.44), 0.17, -1.27),
]


@pytest.fixture(scope="module")
def est():
    return SilhouetteFitEstimator(SCENE)


def test_registered():
    assert "fit" in available("flex")
    assert get_flex("fit") is SilhouetteFitEstimator


def test_unknown_option_is_rejected_by_name():
    from poseflex_classic.estimators import OptionError

    with pytest.raises(OptionError, match="huber_pixels"):
        SilhouetteFitEstimator(SCENE, huber_pixels=2.0)
    assert {"huber_px", "bend_prior", "min_area_px", "warm_accept_px"} <= SilhouetteFitEstimator.option_names()


@pytest.mark.parametrize("theta", [0.0, 1e-5, 0.4])
def test_symbolic_model_matches_numpy_kinematics_and_camera(theta):
    model = build_silhouette_model(SCENE, n_samples=12, n_batch=2)
    q = np.array([theta, -theta, 0.1, 0.7])
    uv, J_uv, half, J_half, _, z = model.unpack(model.silhouette(q))
    P, _ = arm_frames(SCENE.arm, q, model.s)
    ref = project_points(SCENE.camera, P, SCENE.T_cam_robot)
    np.testing.assert_allclose(uv[:, : model.n_samples].T, ref, atol=1e-8)
    assert np.all(np.isfinite(J_uv)) and np.all(np.isfinite(J_half))
    # projected half-width is about f r / Z; barrel distortion (k1 < 0) only narrows it off-axis
    far = z[: model.n_samples] > 15
    ratio = half[far] / (300 * 2.0 / z[: model.n_samples][far])
    assert np.all(ratio < 1.05) and np.all(ratio > 0.6), ratio
    # Jacobian against central differences, also at the straight arm
    eps = 1e-6
    for k in range(4):
        dq = np.zeros(4)
        dq[k] = eps
        up = model.unpack(model.silhouette(q + dq))[0]
        dn = model.unpack(model.silhouette(q - dq))[0]
        fd = ((up - dn) / (2 * eps)).T.ravel()
        np.testing.assert_allclose(J_uv[:, k], fd, atol=1e-3 * max(1, np.abs(fd).max()))


def test_signed_distance_sign_and_border():
    m = np.zeros((20, 30), bool)
    m[10:, 10:20] = True  # touches the bottom border
    d = mask_signed_distance(m, pad=8)
    assert d[8 + 15, 8 + 15] < 0 and d[8 + 2, 8 + 2] > 0
    # the bottom border is not an outline: depth inside grows with the distance to the sides
    assert d[8 + 19, 8 + 15] == pytest.approx(d[8 + 15, 8 + 15])


@pytest.mark.parametrize("pose", POSES)
def test_round_trip_clean(est, pose):
    mask = render_mask(SCENE, pose)
    r = est.estimate(FlexFrame("x", mask=mask))
    assert r.ok, r.status
    err = flex_errors_deg(pose.as_array()[None], r.pose.as_array()[None])[0]
    # mask quantisation (<= 0.5 px per boundary pixel) moves the pose by well under 2 degrees
    assert np.all(err < 2.0), err
    assert r.extras["rms_px"] < 1.0
    assert r.std is not None and r.std.shape == (4,)
    assert np.all(np.isfinite(r.std)) and np.all(r.std > 0)


def test_sigma_grows_with_boundary_noise(est):
    pose = POSES[0]
    mask = render_mask(SCENE, pose)
    rng = np.random.default_rng(0)
    clean = est.estimate(FlexFrame("a", mask=mask))
    from poseflex_classic.flex.sim.corrupt import _mask_noise

    noisy = est.estimate(FlexFrame("b", mask=_mask_noise(mask, 0.8, rng)))
    assert clean.ok and noisy.ok
    assert np.all(noisy.std > clean.std)


def test_warm_start_from_nearby_pose(est):
    pose = POSES[1]
    mask = render_mask(SCENE, pose)
    near = PCCPose.from_array(pose.as_array() + np.array([0.05, -0.05, 0.02, 0.08]))
    r = est.estimate(FlexFrame("x", mask=mask), init=near)
    assert r.ok
    assert r.extras["starts"] == 1  # the warm fit was accepted: no cold starts
    err = flex_errors_deg(pose.as_array()[None], r.pose.as_array()[None])[0]
    assert np.all(err < 2.0), err
    # the attribute form a tracker uses
    est.init = near
    try:
        r2 = est.estimate(FlexFrame("x", mask=mask))
    finally:
        est.init = None
    assert r2.extras["starts"] == 1
    np.testing.assert_allclose(r2.pose.as_array(), r.pose.as_array(), atol=1e-9)


@pytest.mark.parametrize("pose", POSES)
def test_solves_from_nearby_starts_meet_on_the_smoothed_distance_image(est, pose):
    # on the raw distance image the outline's staircase stops solves where they happen to be
    # (the spread of six solves from starts within 0.03 rad was 0.8-4.3 degrees in beta); on
    # the smoothed one they meet
    q = pose.as_array()
    sdf = smooth_distance(mask_signed_distance(clean_mask(render_mask(SCENE, q))), est.solver.sdf_smooth_px)
    rng = np.random.default_rng(0)
    sols = np.array([est.solver.solve(q + rng.normal(0.0, 0.03, q.size), sdf).q for _ in range(6)])
    spread = np.degrees(np.ptp(sols, axis=0))
    assert np.all(spread < 0.2), spread


def test_a_hidden_distal_bend_is_unresolved_and_the_rest_stays_resolved(est):
    # G3 seed 300 frame 3 (rounded): the distal segment is hidden whichever way it bends, so
    # beta and -beta render the very same mask; the other three parameters are seen
    q = np.radians([48.9, -35.0, -17.0, 101.3])
    mask = render_mask(SCENE, q)
    mirror = q.copy()
    mirror[1] = -mirror[1]
    assert np.array_equal(mask, render_mask(SCENE, mirror))
    r = est.estimate(FlexFrame("x", mask=mask), init=PCCPose.from_array(q))
    # SPEC section 5: a row with a guess, ``uncertain``, its sigma at least the spread of the
    # values the mask allows (beta and -beta alike: a width of 70 degrees or more)
    assert r.has_pose and r.status == "uncertain", r.status
    std = np.degrees(r.std)
    assert np.isfinite(std[1]) and std[1] >= 70.0 / np.sqrt(12.0), std
    assert np.all(std[[0, 2, 3]] < 10.0), std


@pytest.mark.slow
def test_a_hidden_distal_bend_comes_out_straight_from_a_cold_start(est):
    # the same frame from a cold start: the mask does not show beta (every beta from about -64 to
    # the limit renders it), so the fit's bend prior takes the least bend the mask allows, the
    # straight one; without the prior, beta stays wherever the search's start left it
    q = np.radians([48.9, -35.0, -17.0, 101.3])
    frame = FlexFrame("x", mask=render_mask(SCENE, q))
    r = est.estimate(frame)
    assert r.status == "uncertain" and abs(np.degrees(r.pose.bends[1])) < 1.0, np.degrees(r.pose.as_array())
    assert np.all(flex_errors_deg(q[None], r.pose.as_array()[None])[0, [0, 2, 3]] < 2.0)
    free = SilhouetteFitEstimator(SCENE, bend_prior=0.0).estimate(frame)
    assert abs(np.degrees(free.pose.bends[1])) > 10.0


def test_solver_built_once(est):
    solver, fn = est.solver, est.solver.model.silhouette
    for pose in POSES[:2]:
        est.estimate(FlexFrame("x", mask=render_mask(SCENE, pose)))
    assert est.solver is solver and est.solver.model.silhouette is fn


def test_empty_and_tiny_masks_fail_cleanly(est):
    H, W = SCENE.camera.shape
    r = est.estimate(FlexFrame("e", mask=np.zeros((H, W), bool)))
    assert not r.ok and r.status == "empty-mask" and r.pose is None
    m = np.zeros((H, W), bool)
    m[100:105, 100:105] = True
    r = est.estimate(FlexFrame("t", mask=m))
    assert not r.ok and r.status == "no-arm"
    r = est.estimate(FlexFrame("w", mask=np.ones((10, 10), bool)))
    assert not r.ok and r.status == f"bad-frame: w: mask is 10x10, camera is {W}x{H}"
    r = est.estimate(FlexFrame("n"))
    assert not r.ok and r.status == "bad-frame: n: no mask or image"


def test_solver_failure_becomes_failed_result(est, monkeypatch):
    def boom(*a, **k):
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(est.solver, "solve", boom)
    r = est.estimate(FlexFrame("x", mask=render_mask(SCENE, POSES[0])))
    assert not r.ok and r.status == "solver: singular matrix"


def test_lost_edge_pixels_draw_no_outline_through_the_root():
    from poseflex_classic.flex.mask import clean_mask

    m = np.zeros((40, 60), bool)
    m[15:, 20:40] = True  # the arm leaves the image at the bottom
    lost = m.copy()
    lost[-2:] = False  # a segmentation (or a warp) lost the bottom rows
    lost[-6:-3, 28:31] = False  # and a small hole near the edge joins them
    lost[-3:-2, 29] = False
    d_ref = mask_signed_distance(m, pad=8)
    d = mask_signed_distance(clean_mask(lost), pad=8)
    # inside the arm near the bottom edge the depth is the distance to the sides, as without loss
    np.testing.assert_allclose(d[8 + 36 : 8 + 40, 8 + 25 : 8 + 35], d_ref[8 + 36 : 8 + 40, 8 + 25 : 8 + 35])
    assert clean_mask(lost)[-5, 29]  # the hole that touched the lost strip is filled


@pytest.mark.slow
def test_sigma_scale_is_per_parameter(est):
    plain = SilhouetteFitEstimator(SCENE, sigma_scale=1.0)
    default = est
    assert plain.solver.sigma_scale.shape == (4,) and np.all(plain.solver.sigma_scale == 1.0)
    mask = render_mask(SCENE, POSES[0])
    a = plain.estimate(FlexFrame("x", mask=mask))
    b = default.estimate(FlexFrame("x", mask=mask))
    np.testing.assert_allclose(b.std / a.std, default.solver.sigma_scale, rtol=1e-6)


def _clean_mask_reference(mask, min_blob_px=60, border=3, max_hole_px=80):
    """clean_mask's rule on the whole image with scipy's labelling (an independent version)."""
    from scipy import ndimage

    m = mask.copy()
    b = min(border, (min(m.shape) - 1) // 2)
    if b > 0:
        m = np.pad(m[b:-b, b:-b], b, mode="edge")
    lab, n = ndimage.label(m, structure=np.ones((3, 3)))
    if n > 1:
        sizes = ndimage.sum(m, lab, range(1, n + 1))
        keep = np.concatenate([[False], sizes >= min(min_blob_px, sizes.max())])
        m = keep[lab]
    bg, nb = ndimage.label(~m)  # 4-connected
    out = m.copy()
    edge = set(np.unique(np.concatenate([bg[0], bg[-1], bg[:, 0], bg[:, -1]]))) - {0}
    for k in range(1, nb + 1):
        piece = bg == k
        if k not in edge or piece.sum() < max_hole_px:
            out |= piece
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(12, 40), st.integers(12, 40))
def test_clean_mask_matches_whole_image_rule(seed, H, W):
    from poseflex_classic.flex.mask import clean_mask

    rng = np.random.default_rng(seed)
    m = np.zeros((H, W), bool)
    for _ in range(rng.integers(1, 5)):  # a few rectangles with holes, some touching the edges
        y, x = rng.integers(0, H), rng.integers(0, W)
        m[y : y + rng.integers(2, H), x : x + rng.integers(2, W)] = True
    m &= rng.random((H, W)) > 0.1
    np.testing.assert_array_equal(
        clean_mask(m, min_blob_px=6, max_hole_px=8), _clean_mask_reference(m, min_blob_px=6, max_hole_px=8)
    )


def test_foreshortened_distal_edge_points_are_hidden(est):
    # the distal segment bends away and runs inside the silhouette of the nearer parts: its edge
    # points must count as hidden, or the true pose's outline residuals are several pixels
    q = np.array([0.32204357, -0.17990771, -0.20431051, 1.613976])
    from poseflex_classic.flex.mask import clean_mask

    sdf = mask_signed_distance(clean_mask(render_mask(SCENE, q)))
    solver = est.solver
    M = solver.model.n_samples
    edge = slice(M, 3 * M)
    assert solver.exact_cover
    r = solver.residuals(q, sdf)
    seen = r.values[edge][r.active[edge] > 0]
    assert np.sqrt(np.mean(seen**2)) < 0.6 and np.abs(seen).max() < 2.0
    rc = solver.residuals(q, sdf, covered=solver.covered(q, exact=False))
    assert np.abs(rc.values[edge][rc.active[edge] > 0]).max() > 4.0  # the capsule test alone misses them


def test_pixel_misfit_tells_apart_basins_the_outline_does_not(est):
    truth = np.array([0.59, -0.79, 0.0, 1.58])
    other = np.array([0.61, 0.90, 0.0, 1.58])  # distal bend mirrored: outline costs nearly equal
    obs = render_mask(SCENE, truth)
    assert est.solver.pixel_misfit(truth, obs) + 50 < est.solver.pixel_misfit(other, obs)


@pytest.mark.parametrize("q", [POSES[0].as_array(), np.array([0.6, -0.8, 0.2, 1.6]), np.array([0.2, 0.1, 0.0, 0.0])])
def test_pixel_misfit_on_the_box_is_the_whole_image_sum(est, q):
    # summed on the rendered arm's box plus the observed pixels outside it
    from poseflex_classic.flex.sim.render import render_coverage

    obs = render_mask(SCENE, np.array([0.59, -0.79, 0.0, 1.58]))
    obs[:40, :40] = True  # observed pixels far from the arm count too
    whole = float(np.abs(render_coverage(SCENE, q, supersample=2, n_rim=24, step_mm=0.5) - obs).sum())
    assert est.solver.pixel_misfit(q, obs) == pytest.approx(whole, rel=1e-5)


@pytest.mark.parametrize(
    "q",
    [
        (0.35966736, -0.57507069, 0.1908696, 0.01263382),  # G3 seed 100, frames 16 and 18
        (0.48013818, -0.91860454, 0.20570094, 2.77044677),
    ],
)
def test_escalation_recovers_a_roll_every_start_missed(est, q):
    # every first-round start ends a quarter turn off in roll (the mask then misses thousands of
    # pixels); the further grid starts find the true basin
    q = np.asarray(q)
    r = est.estimate(FlexFrame("x", mask=render_mask(SCENE, q)))
    assert r.ok
    err = flex_errors_deg(q[None], r.pose.as_array()[None])[0]
    assert np.all(err < 2.0), err


def test_skeleton_runs_only_when_the_grid_fits_poorly(est, monkeypatch):
    calls = []
    orig = est.skeleton_starts
    monkeypatch.setattr(est, "skeleton_starts", lambda frame: calls.append(1) or orig(frame))
    mask = render_mask(SCENE, POSES[0])
    r = est.estimate(FlexFrame("x", mask=mask))
    assert r.ok and r.extras["rms_px"] < 1.2 and not calls  # clean: the grid's fit is good
    # every grid fit counts as poor: the skeleton's starts compete
    monkeypatch.setattr(est.solver, "skip_skeleton_px", 0.0)
    r2 = est.estimate(FlexFrame("x", mask=mask))
    assert r2.ok and calls
    err = flex_errors_deg(POSES[0].as_array()[None], r2.pose.as_array()[None])[0]
    assert np.all(err < 2.0), err
