"""Tests of the skeleton estimator: path extraction, Bezier fit, lifting and PCC round trips.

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
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.model.arm import arm_frames
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.skeleton.bezier import bezier_points, fit_bezier
from poseflex_classic.flex.skeleton.estimator import (
    SkeletonEstimator,
    _Backbone,
    _bilinear,
    _mask_residuals,
    clean_mask,
    fit_pcc_to_mask,
    lift_curve,
    signed_edge_distance,
    silhouette_contour,
    skeleton_path,
)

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


@pytest.mark.parametrize("q", [[0.6, -0.45, 0.1, 1.0], [0.0, 0.0, 0.2, -2.0], [1.2, 1.0, -0.3, 3.0]])
def test_fast_backbone_matches_arm_frames(q):
    s = np.linspace(0.0, SCENE.arm.length, 50)
    np.testing.assert_allclose(_Backbone(SCENE.arm, s)(q), arm_frames(SCENE.arm, q, s)[0], atol=1e-9)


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
    path = skeleton_path(clean_mask(ring)[0])
    assert path is not None and len(path.uv_px) > 50
    loop = np.zeros((60, 60), bool)
    loop[10:50, 10:50] = True
    loop[20:40, 20:40] = False  # a closed ring, no border, no ends
    assert skeleton_path(loop) is None or len(skeleton_path(loop).uv_px) >= 2


def test_clean_mask_keeps_border_component_and_fills_holes():
    m = np.zeros((100, 100), bool)
    m[50:100, 40:60] = True
    m[70:75, 48:52] = False  # a hole
    m[5:30, 5:35] = True  # a bigger blob that does not touch the border
    out, on_border = clean_mask(m)
    assert on_border and out[72, 50] and not out[10, 10]
    assert not clean_mask(np.zeros((10, 10)))[0].any()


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


def test_signed_edge_distance_crosses_zero_at_the_pixel_edge():
    m = np.zeros((20, 30), bool)
    m[5:15, 4:20] = True  # columns 4..19 inside: the right edge lies at u = 19.5
    g = signed_edge_distance(m)
    assert g[10, 12] > 3 and g[10, 25] < -3
    u = np.array([19.0, 19.5, 20.0, 21.0])
    np.testing.assert_allclose(_bilinear(g, u, np.full(4, 10.0)), [0.5, 0.0, -0.5, -1.5], atol=1e-6)


def _fit_inputs(q):
    mask = render_mask(SCENE, q, supersample=2)
    field, origin = SkeletonEstimator._edge_field(mask)
    contour, border = silhouette_contour(mask)
    return field, origin, contour[~border][::10]


@pytest.mark.parametrize("q", [[0.6, 0.45, 0.1, -0.8], [0.9, -0.7, -0.2, -1.0]])
def test_silhouette_generators_lie_on_the_rendered_edge(q):
    """At the true pose the model's outline points sit on the mask's edge (sub-pixel)."""
    field, origin, cover = _fit_inputs(q)
    res = _mask_residuals(SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, curve_px=cover, origin_px=origin)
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
    fast = _mask_residuals(*args, compiled=True, **kw)(Q)
    slow = _mask_residuals(*args, compiled=False, **kw)(Q)
    np.testing.assert_allclose(fast, slow, atol=1e-8)


@pytest.mark.parametrize("q", [[0.6, 0.45, 0.1, -0.8], [0.6, 0.45, 0.1, -2.5], [0.3, 0.8, -0.2, 0.4]])
def test_round_trip(estimator, q):
    res = _estimate(estimator, q)
    e = _errors(q, res)
    assert np.all(e < 3.0), e
    assert res.std is not None and np.all(np.degrees(res.std[:2]) < 3.0)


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
    e = _errors(q, _estimate(estimator, q))
    assert np.isnan(e[3])  # the roll of a straight arm is unobservable (NaN)
    assert np.all(e[:3] < 3.0), e


def test_s_shaped_arm(estimator):
    q = [0.6, -0.6, 0.1, -2.6]
    res = _estimate(estimator, q)
    e = _errors(q, res)
    assert res.pose.bends[0] > 0 and res.pose.bends[1] < 0  # opposite signs recovered
    # the distal segment bends away from the camera here: its bend is the least observed
    assert e[0] < 3.0 and e[1] < 8.0 and e[2] < 3.0 and e[3] < 3.0, e


def test_curl_back_returns_result_or_clear_failure(estimator):
    res = _estimate(estimator, [1.2, 1.0, 0.0, 1.57])  # curls back down over its own root
    # the mask is one blob: the fit still gives a pose from the outline, and says whether the
    # distal bend (hidden behind the proximal segment) is constrained
    assert res.pose is not None and np.all(np.isfinite(res.pose.as_array()))
    assert res.status in ("ok", "ambiguous")
    e = flex_errors_deg([[1.2, 1.0, 0.0, 1.57]], [res.pose.as_array()])[0]
    # the visible part is right to within the blob's ambiguity (measured 7, 0.1, 4 degrees)
    assert e[0] < 12.0 and e[2] < 3.0 and e[3] < 8.0, e
    if res.status == "ok":
        assert e[1] < 5.0, e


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
    assert res.pose is not None and res.status in ("ok", "partial", "ambiguous")
    e = flex_errors_deg([q], [res.pose.as_array()])[0]
    assert e[0] < 5.0 and e[2] < 5.0, e


def test_empty_and_missing_input_give_failed_rows(estimator):
    res = estimator.safe_estimate(FlexFrame("e", mask=np.zeros(SCENE.camera.shape, bool)))
    assert not res.ok and res.status == "empty-mask" and res.pose is None
    assert estimator.safe_estimate(FlexFrame("n")).status == "no-input"
    assert estimator.safe_estimate(FlexFrame("s", mask=np.ones((10, 10), bool))).status == "mask-size"
    tiny = np.zeros(SCENE.camera.shape, bool)
    tiny[470:480, 300:304] = True
    assert estimator.safe_estimate(FlexFrame("t", mask=tiny)).status == "too-short"


def test_compiled_fit_matches_numpy_loop():
    """The compiled Levenberg-Marquardt loop takes the same steps as the numpy one."""
    q = np.array([0.7, -0.5, 0.15, 1.0])
    field, origin, cover = _fit_inputs(q)
    starts = q + np.array([[0.2, -0.3, 0.05, 0.4], [-0.1, 0.4, -0.05, -0.3]])
    kw = dict(curve_px=cover, origin_px=origin, max_iter=6, coarse_iter=3, n_multi=2)
    args = (SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, starts)
    fast = fit_pcc_to_mask(*args, compiled=True, **kw)
    slow = fit_pcc_to_mask(*args, compiled=False, **kw)
    assert fast.nfev == slow.nfev
    np.testing.assert_allclose(fast.q, slow.q, atol=1e-6)
    np.testing.assert_allclose(fast.cost, slow.cost, rtol=1e-6)
    res = _mask_residuals(SCENE.arm, SCENE.T_cam_robot, SCENE.camera, field, curve_px=cover, origin_px=origin)
    start_cost = 4.5 * np.log1p((res(starts) / 3.0) ** 2).sum(-1)
    assert fast.cost < 0.5 * start_cost.min()  # it got somewhere


def test_bounded_grid_costs_keep_the_cheapest():
    """The compiled grid drops hopeless poses early but ranks the cheapest exactly."""
    from poseflex_classic.flex.skeleton._kernel import grid_costs

    q = np.array([0.7, -0.5, 0.15, 1.0])
    field, origin, cover = _fit_inputs(q)
    res = _mask_residuals(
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
    np.testing.assert_allclose(np.degrees(res.pose.as_array()), np.degrees(full.pose.as_array()), atol=0.5)
    assert np.all(_errors(q, res) < 3.0)
