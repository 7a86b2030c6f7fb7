"""Honest rows of the skeleton estimator on a random scene (SPEC section 5, issue 17).

Scales from the scene: the thresholds follow the arm's projected radius and the image size,
the grid spans the joint limits. Statuses: a distal bend hidden behind the proximal segment is
``uncertain`` with a sigma at least the spread of the values the mask allows (W / sqrt(12)), a
mask that is not this arm's gives ``poor-fit`` with a pose, a clear view is ``ok``.
"""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.base import OK, POOR_FIT, UNCERTAIN, FlexResult
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.io.dataset import read_pose_csv, write_pose_csv
from poseflex_classic.flex.model.scales import scene_scales
from poseflex_classic.flex.sim.corrupt import _mask_noise
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator
from poseflex_classic.flex.skeleton.tube import grid_poses

SCENE = random_scene(1002)  # two segments, f 375 px, 736x552


@pytest.fixture(scope="module")
def est():
    return SkeletonEstimator(SCENE)


def test_scales_and_grid_follow_the_scene(est):
    sc = scene_scales(SCENE)
    assert est.min_piece_px == int((0.75 * sc.radius_px) ** 2)
    assert est.max_pixels == int(0.1 * 736 * 552)
    wide = SCENE.replace(arm=SCENE.arm.replace(radius=2 * SCENE.arm.radius))
    assert scene_scales(wide).radius_px > 1.8 * sc.radius_px
    Q = grid_poses(SCENE.arm, est.grid_shape)
    assert Q[:, 0].max() > 0.9 * SCENE.arm.bend_limit and Q[:, 1].min() < -0.9 * SCENE.arm.bend_limit
    assert np.abs(Q[:, 2]).max() > 0.9 * SCENE.arm.yaw_limit


def test_clear_view_is_ok(est):
    q = np.array([0.6, 0.4, 0.1, 0.5])
    res = est.estimate(FlexFrame("c", mask=render_mask(SCENE, q)))
    assert res.status == OK, res.status
    assert np.all(flex_errors_deg([q], [res.pose.as_array()])[0] < 3.0)


def test_hidden_distal_bend_is_uncertain_with_a_wide_sigma():
    # a straight-on view whose distal segment bends along the line of sight: the tube cost of
    # many distal bends is the same, and the row must say so
    arm = SCENE.arm.replace(segment_lengths=(SCENE.arm.segment_lengths[0], 4.0), tip_length=0.0)
    scene = SCENE.replace(arm=arm)
    est = SkeletonEstimator(scene, max_bend_std=np.radians(3.0))
    q = np.array([0.0, 0.0, 0.0, 0.0])
    res = est.estimate(FlexFrame("h", mask=render_mask(scene, q)))
    assert res.pose is not None and res.status == UNCERTAIN, res.status
    W = res.extras["allowed_width"]
    assert np.all(res.std >= W / np.sqrt(12.0) - 1e-12)
    assert np.max(W) > np.radians(10.0)  # the mask allows a wide spread of some parameter


def test_wrong_mask_is_poor_fit_with_a_pose(est):
    q = np.array([0.6, 0.4, 0.1, 0.5])
    mask = render_mask(SCENE, q)
    vv, uu = np.nonzero(mask)
    bad = mask.copy()
    # a slab glued to the side of the arm: no pose of this arm renders it
    bad[vv.min() : vv.max(), max(uu.min() - 60, 0) : uu.min() + 1] = True
    res = est.estimate(FlexFrame("p", mask=bad))
    assert res.status == POOR_FIT and res.pose is not None, res.status
    assert res.extras["excess_px"] > est.excess_px


def test_damaged_masks_of_the_right_pose_are_not_poor_fit(est):
    # the noise model: a correct pose's render against a noisy mask misses by a boundary band
    # both ways, against an occluded one only by render pixels the mask lost
    q = np.array([0.6, 0.4, 0.1, 0.5])
    mask = render_mask(SCENE, q)
    rng = np.random.default_rng(3)
    noisy = _mask_noise(mask, 0.5, rng)  # the simulator's mask-noise:0.5
    res = est.estimate(FlexFrame("n", mask=noisy))
    assert res.status != POOR_FIT and res.extras["excess_px"] < est.excess_px, res.extras["excess_px"]
    assert np.all(flex_errors_deg([q], [res.pose.as_array()])[0][:2] < 5.0)
    uu = np.nonzero(mask)[1]
    hidden = mask.copy()
    um = int(np.median(uu))
    hidden[:, um : um + 12] = False  # a bar across the arm
    e, m, L = est._split(q, hidden)
    assert e < 0.1 * L < m  # nothing outside the render, the bar's pixels missing
    res = est.estimate(FlexFrame("o", mask=hidden))
    assert res.status != POOR_FIT, res.extras["excess_px"]


def test_uncertain_and_poor_fit_rows_carry_values(tmp_path):
    pose = random_scene(3).arm  # any arm: only the CSV rows matter here
    from poseflex_classic.flex.model.arm import PCCPose

    p = PCCPose.from_array([0.5] * pose.n_segments + [0.1, 0.2])
    rows = [FlexResult(p, UNCERTAIN, 1.0, np.ones(pose.n_segments + 2)), FlexResult(p, POOR_FIT), FlexResult.failed("no-arm")]
    write_pose_csv(tmp_path / "e.csv", ["a", "b", "c"], rows)
    t = read_pose_csv(tmp_path / "e.csv")
    assert np.all(np.isfinite(t.q[:2])) and np.all(np.isnan(t.q[2]))
    assert t.status == [UNCERTAIN, POOR_FIT, "no-arm"]


def test_alternative_hypotheses_widen_the_sigma(est):
    # a hypothesis the mask cannot tell from the answer (its render fits as well) widens each
    # sigma to the distance between them over sqrt(3); one that renders worse does not
    q = np.array([0.6, 0.4, 0.1, 0.5])
    res = est.estimate(FlexFrame("c", mask=render_mask(SCENE, q)))
    spread = res.extras["alt_spread"]
    assert np.all(res.std >= spread / np.sqrt(3.0) - 1e-12)
    e, m, L = est._split(res.pose.as_array(), est._split_cache[0])
    other = res.pose.as_array().copy()
    other[1] += 0.5
    e2, m2, _ = est._split(other, est._split_cache[0])
    assert (e2 + m2) / L > (e + m) / L + est.alt_tol  # a wrong distal bend renders far worse


def test_a_stub_of_the_arm_gives_a_pose_with_wide_sigmas():
    # the arm mostly out of view: a blob on the image border, too short for a skeleton path; the
    # row still carries a pose (a line through the mask's deepest point stands in for the
    # curve), every sigma spans its joint range, and the status is never ok
    scene = random_scene(2001)
    est = SkeletonEstimator(scene)
    q = np.array([1.11, 0.45, 0.2, -0.18])
    mask = render_mask(scene, q)
    res = est.estimate(FlexFrame("s", mask=mask))
    assert res.extras["stub"] and res.pose is not None and res.status in (UNCERTAIN, POOR_FIT)
    assert np.all(np.degrees(res.std[:2]) > 50.0) and np.degrees(res.std[-1]) > 100.0, np.degrees(res.std)
    assert np.all(np.isfinite(res.pose.as_array()))
    # a clear view of the same arm is no stub
    assert not est.estimate(FlexFrame("c", mask=render_mask(scene, [0.5, 0.3, 0.0, 1.0]))).extras["stub"]


def test_allowed_widths_window_gives_the_whole_sweep():
    # a windowed sweep first, the whole range only where the allowed run reaches the window's
    # edge: the same widths as one whole sweep, for narrow, wide and wrapped (roll) valleys
    from poseflex_classic.flex.skeleton.judge import allowed_widths

    q = np.array([0.3, -0.2, 0.1, 2.9])
    scale = np.array([0.02, 0.5, 0.05, 3.0])  # rad per sigma: narrow, wide, narrow, flat roll

    def residuals(Q):
        d = Q - q
        d[:, -1] = np.angle(np.exp(1j * d[:, -1]))
        return d / scale

    lo, hi = np.array([-1.5, -1.5, -0.5, -np.pi]), np.array([1.5, 1.5, 0.5, np.pi])
    whole = allowed_widths(residuals, q, lo, hi, step=np.radians(2.5), tol=4.0, window=10**6)
    for w in (1, 3, 8):
        np.testing.assert_array_equal(allowed_widths(residuals, q, lo, hi, step=np.radians(2.5), tol=4.0, window=w), whole)
    assert whole[1] > 5 * whole[0] and whole[-1] > np.pi  # the wide runs did leave the window


def test_early_exit_by_the_render_on_a_scene_of_another_noise_level():
    # on this scene the closed-form fit's tube cost at the truth is ~70, above early_cost (25,
    # the default scene's noise level); its render matching the clean mask skips the search,
    # with the pose of the full search
    scene = random_scene(2000)
    q = [0.4, 0.6, -0.1, -1.0]
    mask = render_mask(scene, q)
    res = SkeletonEstimator(scene).estimate(FlexFrame("a", mask=mask))
    assert res.extras["grid_skipped"] and res.extras["fit_cost"] > 25.0 and res.status == OK
    full = SkeletonEstimator(scene, early_render=None).estimate(FlexFrame("b", mask=mask))
    assert not full.extras["grid_skipped"]
    np.testing.assert_allclose(np.degrees(res.pose.as_array()), np.degrees(full.pose.as_array()), atol=0.5)


def test_hops_restart_every_bend_after_the_first():
    # on three segments the middle and distal bends trade against each other: both are hopped
    est3 = SkeletonEstimator(random_scene(1005))
    q = np.array([0.5, 0.8, -0.7, -0.1, -2.0])
    moved = {int(np.flatnonzero(np.abs(x - q) > 1e-12)[0]) for x in est3._hops(q)}
    assert moved == {1, 2}
    est2 = SkeletonEstimator(SCENE)
    assert {int(np.flatnonzero(np.abs(x - q[[0, 1, 3, 4]]) > 1e-12)[0]) for x in est2._hops(q[[0, 1, 3, 4]])} == {1}
