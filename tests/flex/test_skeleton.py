"""Tests of the skeleton estimator: path extraction, Bezier fit, lifting, tube fit and round trips.

Masks come from the exact renderer at ``supersample=2`` (boundaries within about a quarter
pixel). The tube fit matches the outline to a fraction of a pixel, which on well-conditioned
views puts every angle within about 1-2 degrees (measured 0.1-1.2); the round-trip tolerances
of 3 degrees leave room for the pixel quantisation of the mask and are tight enough to catch a
wrong sign, a swapped segment, a lost roll or a biased silhouette model.
"""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.camera import project_points, transform_points
from poseflex_classic.estimators import FlexFrame, get_flex
from poseflex_classic.flex.base import NO_ARM, OK, POOR_FIT, UNCERTAIN, OptionError, bad_frame
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.mask import clean_mask
from poseflex_classic.flex.model.arm import arm_frames
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.skeleton.bezier import bezier_points, fit_bezier
from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator
from poseflex_classic.flex.skeleton.graph import arc_length_px, skeleton_path
from poseflex_classic.flex.skeleton.lift import lift_curve, silhouette_contour
from poseflex_classic.flex.skeleton.tube import edge_field, fit_pcc_to_mask, lookup, mask_residuals

SCENE = default_scene()


@pytest.fixture(scope="module")
def estimator():
    return SkeletonEstimator(SCENE)


def _estimate(estimator, q):
    mask = render_mask(SCENE, q, supersample=2)
    return estimator.estimate(FlexFrame("t", mask=mask))


def _errors(q, res):
    assert res.ok, res.status
    return flex_errors_deg([q], [res.pose.as_array()])[0]


def test_registered():
    assert get_flex("skeleton") is SkeletonEstimator


def test_unknown_option_is_rejected():
    with pytest.raises(OptionError, match="smooth_pixels"):
        SkeletonEstimator(SCENE, smooth_pixels=3)


def test_bezier_exact_and_robust():
    rng = np.random.default_rng(0)
    ctrl = np.array([[0, 0], [30, 80], [90, 100], [140, 40]], float)
    p = bezier_points(ctrl, np.linspace(0, 1, 120))
    # chord-length parameters are refined by alternation, which converges slowly but surely
    rms = [fit_bezier(p, degree=3, n_refine=n).rms for n in (0, 2, 10)]
    assert rms[0] > rms[1] > rms[2] and rms[1] < 1.0 and rms[2] < 0.1, rms
    noisy = p + rng.normal(0, 0.3, p.shape)
    noisy[::15] += 25.0  # a few gross outliers (spur pixels)
    fit = fit_bezier(noisy, degree=3, f_scale=1.0)
    inlier = np.ones(len(p), bool)
    inlier[::15] = False
    assert np.median(fit.residual[inlier]) < 0.6
    with pytest.raises(ValueError, match="points"):
        fit_bezier(p[:3], degree=3)


def test_skeleton_path_prunes_spur_and_survives_loop():
    m = np.zeros((120, 100), bool)
    m[30:120, 45:56] = True  # a bar entering from the bottom border
    m[70:76, 56:72] = True  # a spur to the right, shorter than the way to the tip
    path = skeleton_path(m)
    assert path is not None and path.root_on_border and not path.tip_on_border
    assert path.uv_px[0, 1] > 110 and path.uv_px[-1, 1] < 40  # root at the border, tip on top
    assert np.all(path.uv_px[:, 0] < 60)  # never walks the spur
    ring = m.copy()
    ring[5:30, 35:66] = True
    ring[12:23, 42:59] = False  # a loop at the top end
    path = skeleton_path(clean_mask(ring, keep="border-component"))
    assert path is not None and len(path.uv_px) > 50
    assert path.uv_px[0, 1] > 110 and path.uv_px[-1, 1] < 30  # through the loop to its far end


def test_skeleton_path_thinned_at_a_coarser_grid_keeps_the_axis():
    """A wide tube's skeleton at ``min_scale`` 3 follows the same axis as at full resolution."""
    m = np.zeros((200, 240), bool)
    v, u = np.mgrid[:200, :240]
    m |= (np.abs(u - (60 + 0.004 * (200 - v) ** 2)) < 14) & (v > 40)  # a curved band from the bottom
    fine, coarse = skeleton_path(m), skeleton_path(m, min_scale=3)
    assert coarse.scale == 3 and fine.scale == 1 and coarse.root_on_border
    d = np.min(np.linalg.norm(coarse.uv_px[:, None] - fine.uv_px[None], axis=-1), axis=1)
    assert d.max() <= 3 * np.sqrt(2) and d.mean() < 1.5  # within a coarse cell of the fine axis
    assert abs(arc_length_px(coarse.uv_px)[-1] - arc_length_px(fine.uv_px)[-1]) < 10.0
    assert coarse.uv_px[-1, 1] < 50 and fine.uv_px[-1, 1] < 50  # both reach the far end


def test_skeleton_path_of_a_closed_ring_runs_half_way_round():
    loop = np.zeros((60, 60), bool)
    loop[10:50, 10:50] = True
    loop[20:40, 20:40] = False  # a closed ring, no border, no ends
    path = skeleton_path(loop)
    assert path is not None and not path.root_on_border and not path.tip_on_border
    # the farthest pixel from the root along a loop is the opposite side: half the ring (the
    # ring's centre line is 4 x 30 px long), from one corner to the opposite one
    assert 50.0 < arc_length_px(path.uv_px)[-1] < 70.0
    assert np.linalg.norm(path.uv_px[-1] - path.uv_px[0]) > 35.0
    iv, iu = np.round(path.uv_px[:, 1]).astype(int), np.round(path.uv_px[:, 0]).astype(int)
    assert loop[iv, iu].all()


def test_skeleton_path_of_empty_or_tiny_masks_is_none():
    assert skeleton_path(np.zeros((20, 20), bool)) is None
    one = np.zeros((20, 20), bool)
    one[10, 10] = True
    assert skeleton_path(one) is None


def test_lift_curve_range_from_half_width():
    """Lifted range within 10 % of the truth along a visible, untruncated stretch of the arm."""
    q = [0.6, 0.45, 0.1, -0.8]
    mask = render_mask(SCENE, q, supersample=2)
    s = np.linspace(14.0, 32.0, 25)
    P = transform_points(SCENE.T_cam_robot, arm_frames(SCENE.arm, q, s)[0])
    uv = project_points(SCENE.camera, P)
    contour, border = silhouette_contour(mask)
    pts, _, valid, w_px = lift_curve(SCENE.camera, SCENE.arm.radius, uv, contour, border)
    assert valid.sum() >= 15
    rel = np.linalg.norm(pts[valid], axis=1) / np.linalg.norm(P[valid], axis=1) - 1.0
    assert np.median(np.abs(rel)) < 0.1
    assert np.all(w_px[valid] > 3)


def test_edge_field_crosses_zero_at_the_pixel_edge():
    m = np.zeros((40, 50), bool)
    m[15:25, 14:30] = True  # columns 14..29 inside: the right edge lies at u = 29.5
    g, (u0, v0) = edge_field(m)
    assert (u0, v0) == (6, 7)  # the mask's box grown by 8 px
    assert g[20 - v0, 22 - u0] < -3 and g[20 - v0, 37 - u0] > 3  # outside > 0
    u = np.array([29.0, 29.5, 30.0, 31.0]) - u0
    np.testing.assert_allclose(lookup(g, u, np.full(4, 20.0 - v0)), [-0.5, 0.0, 0.5, 1.5], atol=1e-6)


def _fit_inputs(q):
    mask = render_mask(SCENE, q, supersample=2)
    field, origin = edge_field(mask)
    contour, border = silhouette_contour(mask)
    return field, origin, contour[~border][::10]


@pytest.mark.parametrize("q", [[0.6, 0.45, 0.1, -0.8], [0.9, -0.7, -0.2, -1.0]])
def test_silhouette_generators_lie_on_the_rendered_edge(q):
    """At the true pose the model's outline points sit on the mask's edge (sub-pixel)."""
    field, origin, cover = _fit_inputs(q)
    res = mask_residuals(SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, curve_px=cover, origin_px=origin)
    r = res(np.array([q]))[0]
    m = 2 * 37
    edge = r[:m][r[:m] != 0] * 0.5  # back to pixels (sigma 0.5 px)
    assert edge.size > 30
    # the supersample-2 mask quantises the edge to about 0.25 px, the 5x5 chamfer distance adds a
    # little; a biased model (tangent points taken as X +- r n) is off by several pixels
    assert np.median(np.abs(edge)) < 0.5, np.median(np.abs(edge))
    assert np.mean(r[m:] > 1.0) < 0.05  # outline points covered by the true tube
    wrong = res(np.add(q, [0.0, 0.15, 0.0, 0.0])[None])[0]
    assert np.abs(wrong).sum() > 2.0 * np.abs(r).sum()


def test_compiled_residuals_match_numpy_reference():
    q = np.array([0.7, -0.5, 0.15, 1.0])
    field, origin, cover = _fit_inputs(q)
    kw = dict(curve_px=cover, origin_px=origin)
    args = (SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field)
    Q = q + np.random.default_rng(1).normal(0.0, 0.2, (6, 4))
    fast = mask_residuals(*args, compiled=True, **kw)(Q)
    slow = mask_residuals(*args, compiled=False, **kw)(Q)
    np.testing.assert_allclose(fast, slow, atol=1e-8)


@pytest.mark.parametrize("q", [[0.6, 0.45, 0.1, -0.8], [0.6, 0.45, 0.1, -2.5], [0.3, 0.8, -0.2, 0.4]])
def test_round_trip(estimator, q):
    res = _estimate(estimator, q)
    e = _errors(q, res)
    assert np.all(e < 3.0), e
    assert res.std is not None and np.all(np.degrees(res.std[:2]) < 3.0)


def test_coarser_thinning_option_round_trip(estimator):
    # thin_radius_px: the skeleton thinned at the largest factor leaving the radius that wide
    est = SkeletonEstimator(SCENE, thin_radius_px=7.0)
    assert est.thin_scale == int(est.scales.radius_px // 7.0) > 1
    q = [0.6, 0.45, 0.1, -0.8]
    res = _estimate(est, q)
    assert res.extras["skeleton_px"].shape[0] < _estimate(estimator, q).extras["skeleton_px"].shape[0]
    assert np.all(flex_errors_deg([q], [res.pose.as_array()])[0] < 3.0)


def test_round_trip_reports_curve_extras(estimator):
    res = _estimate(estimator, [0.6, 0.45, 0.1, -2.5])
    assert res.ok
    ex = res.extras
    assert ex["curve_px"].shape == (estimator.n_samples, 2)
    assert ex["points_robot"].shape == (estimator.n_samples, 3)
    assert ex["backbone_cam"].shape == (37, 3)
    np.testing.assert_allclose(ex["backbone_cam"][0], SCENE.T_cam_robot[:3, 3], atol=1e-9)
    assert np.isfinite(ex["bezier_rms_px"]) and ex["bezier_rms_px"] < 3.0
    assert np.isfinite(res.cost) and res.pose == res.pose.canonical()


def test_straight_arm(estimator):
    q = [0.0, 0.0, -0.25, 0.0]
    res = _estimate(estimator, q)
    # the roll of a straight arm is unobservable: a guess, with the sigma of the whole circle
    assert res.status == UNCERTAIN and res.std[-1] >= np.radians(10.0)
    e = flex_errors_deg([q], [res.pose.as_array()])[0]
    assert np.isnan(e[3])  # and its error is left out (NaN)
    assert np.all(e[:3] < 3.0), e


def test_s_shaped_arm(estimator):
    q = [0.6, -0.6, 0.1, -2.6]
    res = _estimate(estimator, q)
    assert res.status in (OK, UNCERTAIN), res.status
    e = flex_errors_deg([q], [res.pose.as_array()])[0]
    assert res.pose.bends[0] > 0 and res.pose.bends[1] < 0  # opposite signs recovered
    # the distal segment bends away from the camera here: its bend is the least observed (fits
    # 6-8 deg either side of the answer render within the noise, so the row may say uncertain,
    # its sigma then covering the error)
    assert e[0] < 3.0 and e[1] < 8.0 and e[2] < 3.0 and e[3] < 3.0, e
    if res.status == UNCERTAIN:
        assert np.degrees(res.std[1]) >= e[1] / 3.0 and np.all(np.degrees(res.std[[0, 2, 3]]) < 2.0), res.std


def test_curl_back_returns_result_or_clear_failure(estimator):
    res = _estimate(estimator, [1.2, 1.0, 0.0, 1.57])  # curls back down over its own root
    # the mask is one blob: the fit still gives a pose from the outline, and says whether the
    # distal bend (hidden behind the proximal segment) is constrained
    assert res.pose is not None and np.all(np.isfinite(res.pose.as_array()))
    assert res.status in (OK, UNCERTAIN, POOR_FIT)
    e = flex_errors_deg([[1.2, 1.0, 0.0, 1.57]], [res.pose.as_array()])[0]
    # a row that says ok is right; otherwise the big errors carry a sigma or a poor-fit status
    if res.status == OK:
        assert np.all(np.nan_to_num(e) < 5.0), e
    elif res.status == UNCERTAIN:
        big = np.nan_to_num(e) > 10.0
        assert np.all(np.degrees(res.std[big]) >= e[big] / 3.0) or e[2] < 3.0, (e, res.std)


def test_occluded_tip_is_fitted_or_flagged(estimator):
    q = np.array([0.6, 0.45, 0.1, -0.8])
    mask = render_mask(SCENE, q, supersample=2)
    tip = project_points(
        SCENE.camera, transform_points(SCENE.T_cam_robot, arm_frames(SCENE.arm, q, [SCENE.arm.length - 3.0])[0])
    )[0]
    cut = mask.copy()
    vv, uu = np.mgrid[: mask.shape[0], : mask.shape[1]]
    cut[(uu - tip[0]) ** 2 + (vv - tip[1]) ** 2 < 12.0**2] = False  # a bubble over the tip
    res = estimator.estimate(FlexFrame("o", mask=cut))
    assert res.pose is not None and res.status in (OK, UNCERTAIN, POOR_FIT)
    e = flex_errors_deg([q], [res.pose.as_array()])[0]
    assert e[0] < 5.0 and e[2] < 5.0, e


def test_empty_and_missing_input_give_failed_rows(estimator):
    res = estimator.safe_estimate(FlexFrame("e", mask=np.zeros(SCENE.camera.shape, bool)))
    assert not res.ok and res.status == "empty-mask" and res.pose is None
    assert estimator.safe_estimate(FlexFrame("n")).status == bad_frame("n", "no mask or image")
    size = estimator.safe_estimate(FlexFrame("s", mask=np.ones((10, 10), bool)))
    assert size.status == bad_frame("s", "mask is 10x10, camera is 640x480") and size.pose is None
    tiny = np.zeros(SCENE.camera.shape, bool)
    tiny[470:480, 300:304] = True
    assert estimator.safe_estimate(FlexFrame("t", mask=tiny)).status == NO_ARM


@pytest.mark.parametrize("xtol", [1e-5, 3e-3])
def test_compiled_fit_matches_numpy_loop(xtol):
    """The compiled Levenberg-Marquardt loop takes the same steps as the numpy one (with a loose
    ``xtol`` starts come to rest at different iterations)."""
    q = np.array([0.7, -0.5, 0.15, 1.0])
    field, origin, cover = _fit_inputs(q)
    starts = q + np.array([[0.2, -0.3, 0.05, 0.4], [-0.1, 0.4, -0.05, -0.3], [0.01, 0.0, 0.0, 0.01]])
    kw = dict(curve_px=cover, origin_px=origin, max_iter=6, coarse_iter=3, n_multi=6, xtol=xtol)
    args = (SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, starts)
    fast = fit_pcc_to_mask(*args, compiled=True, **kw)
    slow = fit_pcc_to_mask(*args, compiled=False, **kw)
    assert fast.nfev == slow.nfev
    np.testing.assert_allclose(fast.q, slow.q, atol=1e-6)
    np.testing.assert_allclose(fast.cost, slow.cost, rtol=1e-6)
    res = mask_residuals(SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, curve_px=cover, origin_px=origin)
    start_cost = 4.5 * np.log1p((res(starts) / 3.0) ** 2).sum(-1)
    assert fast.cost < 0.5 * start_cost.min()  # it got somewhere


def test_bounded_grid_costs_keep_the_cheapest():
    """The compiled grid drops hopeless poses early but ranks the cheapest exactly."""
    from poseflex_classic.flex.skeleton._kernel import grid_costs

    q = np.array([0.7, -0.5, 0.15, 1.0])
    field, origin, cover = _fit_inputs(q)
    res = mask_residuals(
        SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, curve_px=cover, origin_px=origin, n_model=11
    )
    Q = q + np.random.default_rng(2).normal(0.0, 0.4, (300, 4))
    full = np.log1p((res(Q) / 3.0) ** 2).sum(-1)
    bounded = grid_costs(Q, 3.0, 5, *res.kernel_args)
    best = np.argsort(full)[:5]
    np.testing.assert_allclose(bounded[best], full[best], rtol=1e-12)
    assert np.array_equal(np.argsort(bounded, kind="stable")[:5], best)
    assert np.isinf(bounded).sum() > 100  # most poses were abandoned
    assert np.all(bounded[np.isfinite(bounded)] >= full[np.isfinite(bounded)] - 1e-9)


def test_early_exit_skips_grid_only_at_noise_level(estimator):
    """A clean view's closed-form fit is at the noise level: no grid, the same pose as with it."""
    q = [0.6, 0.45, 0.1, -0.8]
    res = _estimate(estimator, q)
    assert res.extras["grid_skipped"] and res.extras["fit_cost"] <= estimator.early_cost
    full = _estimate(SkeletonEstimator(SCENE, early_cost=0.0), q)
    assert not full.extras["grid_skipped"]
    # the same pose within what the row says the mask allows (the fit's valley along the distal
    # bend is about a degree wide here: the full search may end lower in it)
    tol = np.maximum(0.5, np.degrees(res.std))
    assert np.all(np.abs(np.degrees(res.pose.as_array() - full.pose.as_array())) <= tol)
    assert np.all(_errors(q, res) < 3.0) and np.all(_errors(q, full) < 3.0)
