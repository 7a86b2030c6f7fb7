"""The fit on any scene: the start table over the joint limits, its private cache, the honest
row statuses (SPEC section 5) and colour frames without masks."""

import dataclasses
import os

import numpy as np
import pytest

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.eval.scenes import g3_masks
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator
from poseflex_classic.flex.fit.solver import SHORT_ITER, SilhouetteSolver, boundary_pixels, poses_close
from poseflex_classic.flex.mask import clean_mask
from poseflex_classic.flex.model.arm import ArmConfig
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.sim.simulate import sample_poses, simulate_frames

SCENE = default_scene()


@pytest.fixture(scope="module")
def est():
    return SilhouetteFitEstimator(SCENE, use_skeleton=False)


def _limited_scene(bend_limit, yaw_limit):
    a = SCENE.arm
    arm = ArmConfig(
        segment_lengths=a.segment_lengths,
        proximal_length=a.proximal_length,
        tip_length=a.tip_length,
        radius=a.radius,
        bend_limit=bend_limit,
        yaw_limit=yaw_limit,
    )
    return SCENE.replace(arm=arm)


def test_table_costs_are_the_batched_costs_of_the_grid(est):
    s = est.solver
    sdf = s.distance_image(clean_mask(render_mask(SCENE, np.array([0.6, -0.4, 0.1, 1.0]))))
    np.testing.assert_allclose(s.table_costs(sdf, far_px=0.0), s.score_poses(s.grid, sdf), rtol=1e-12, atol=1e-9)


def test_a_pose_that_leaves_the_view_costs_more_than_the_arm_on_a_noisy_mask(est):
    # noisy outlines make every point of the right pose cost about the fixed charge of a point
    # outside the view: the charge of such points is their (clamped) distance to the mask, so an
    # arm turned out of the view (the start table's pose that five default-scene mask-noise
    # frames of seeds 101-131 ended in) loses
    s = est.solver
    away = np.array([1.32, -0.54, 1.05, 2.75])
    for f in simulate_frames(SCENE, group="G3", n=4, seed=131, corrupt="mask-noise:0.5"):
        sdf = s.distance_image(clean_mask(f.mask))
        true = s.solve(f.pose.as_array(), sdf)
        gone = s.solve(away, sdf)
        assert gone.n_active < 0.2 * len(gone.active)  # it does leave the view
        assert true.cost < 0.5 * gone.cost, (f.name, true.cost, gone.cost)


def test_the_start_table_spans_the_scene_limits_not_a_simulator_range():
    s = SilhouetteSolver(_limited_scene(1.2, 0.4))
    bends, yaw = s.grid[:, :2], s.grid[:, 2]
    assert np.all(np.abs(bends) <= 1.2) and bends[:, 0].min() > 0.0
    assert bends[:, 0].max() > 0.9 and bends[:, 1].min() < -0.9 and bends[:, 1].max() > 0.9
    assert np.all(np.abs(yaw) <= 0.4) and np.abs(yaw).max() > 0.2


def test_a_planted_table_in_the_cache_is_refused(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("POSEFLEX_CACHE", str(root))
    scene = _limited_scene(1.5, 0.5)
    first = SilhouetteSolver(scene)
    files = sorted((root / "fit-tables").glob("*_uv.npy"))
    assert len(files) == 1 and (files[0].stat().st_mode & 0o022) == 0
    good = np.load(files[0], allow_pickle=False)
    np.testing.assert_array_equal(good, first._table[0])
    # another user's (here: a world-writable) file of the right name and shape is not loaded
    planted = np.zeros_like(good)
    np.save(files[0], planted, allow_pickle=False)
    os.chmod(files[0], 0o666)
    again = SilhouetteSolver(scene)
    np.testing.assert_array_equal(again._table[0], good)


def test_a_mask_no_pose_explains_is_poor_fit_with_a_pose(est):
    a = render_mask(SCENE, np.array([0.7, 0.5, 0.2, 0.3]))
    b = render_mask(SCENE, np.array([0.9, -0.6, -0.2, 2.6]))
    r = est.estimate(FlexFrame("two", mask=a | b))
    assert r.has_pose and r.status == "poor-fit", r.status
    assert r.extras["misfit_px"] > r.extras["misfit_tol_px"]
    # the arm's own mask is not
    r1 = est.estimate(FlexFrame("one", mask=a))
    assert r1.status == "ok" and r1.extras["misfit_px"] < 0.5 * boundary_pixels(a)


def test_a_wrong_pose_is_judged_poor_fit(est):
    s = est.solver
    obs = clean_mask(render_mask(SCENE, np.array([0.7, 0.5, 0.2, 0.3])))
    sdf = s.distance_image(obs)
    right = s.judge(s.solve(np.array([0.7, 0.5, 0.2, 0.3]), sdf), obs, sdf)
    wrong = s.judge(s.solve(np.array([0.7, 0.5, 0.2, 1.9]), sdf, max_iter=1), obs, sdf)
    assert right.status == "ok" and wrong.status == "poor-fit"
    assert wrong.misfit_px > wrong.misfit_tol_px > right.misfit_px


def test_a_colour_frame_without_mask_is_segmented(est):
    # on a frame whose exact mask decides the pose (its fit says ok): a frame whose own mask
    # leaves the pose open moves by tens of degrees with a few pixels of the outline
    for f in simulate_frames(SCENE, group="G3", n=6, seed=5):
        r_mask = est.estimate(FlexFrame("m", mask=f.mask))
        if r_mask.status == "ok":
            break
    assert r_mask.status == "ok", "no frame whose mask decides the pose"
    r = est.estimate(FlexFrame("c", image=f.image))
    assert r.has_pose, r.status
    err = np.degrees(np.abs(r.pose.as_array() - r_mask.pose.as_array()))
    assert err[0] < 5.0 and err[2] < 5.0, (f.name, err)


def test_scene_scales_set_the_pixel_thresholds(est):
    r_px = est.solver.scales.straight_radius_px
    assert est.min_area_px == pytest.approx(0.25 * r_px**2)
    assert est.solver.pad_px == int(np.clip(2 * r_px, 16, 128))
    small = SilhouetteFitEstimator(SCENE, use_skeleton=False, min_area_px=10, pad_px=20)
    assert small.min_area_px == 10 and small.solver.pad_px == 20


def test_an_arm_starting_next_to_the_camera_covers_its_own_mask():
    # random scene 1000 with three segments: the camera 5 mm from the root, so the arm's first
    # millimetres fill the image's lower edge with a tube hundreds of pixels wide; the cover
    # test must count that part (leaving it out charged true poses 10-200 times their outline cost)
    scene = random_scene(1000, n_segments=3)
    s = SilhouetteSolver(scene)
    truth, masks = g3_masks(scene, 4, 0)
    for q, m in zip(truth, masks, strict=True):
        sdf = s.distance_image(clean_mask(m))
        r = s.residuals(q, sdf)
        assert s.cover_cost(s.evaluate(q), sdf) < 0.25 * s.cost(r.values, r.active)


def test_the_start_table_ranks_as_its_full_scores_with_covers_computed_lazily(est):
    s = est.solver
    for f in simulate_frames(SCENE, group="G3", n=3, seed=17):
        obs = clean_mask(f.mask)
        sdf = s.distance_image(obs)
        scores = s.table_scores(sdf, obs)
        ranked = list(s._ranked_table(sdf, obs))
        assert sorted(ranked) == list(range(len(s.grid)))
        np.testing.assert_array_equal(np.diff(scores[ranked]) >= 0, True)
        # the same starts as picking from every row's full score
        picked = []
        for j in np.argsort(scores, kind="stable"):
            if not any(poses_close(s.grid[j], p) for p in picked):
                picked.append(s.grid[j])
            if len(picked) == 6:
                break
        np.testing.assert_array_equal(np.array(s.grid_starts(sdf, 6, obs=obs)), np.array(picked))


def _solved_at_truth(s):
    """A G3-like pose of the default scene, its clean mask and the solver's answer from the truth."""
    q = np.array([0.7, 0.5, 0.2, 0.3])
    obs = clean_mask(render_mask(SCENE, q))
    sdf = s.distance_image(obs)
    return q, obs, sdf, s.solve(q, sdf)


def test_a_wrong_pose_the_outline_prefers_loses_to_the_render_of_the_right_one(est):
    # the outline cost can prefer a wrong pose (here made three times cheaper than the right
    # one, beyond select_ratio): the pose whose render explains the mask wins the final pick
    s = est.solver
    q, obs, sdf, right = _solved_at_truth(s)
    wrong = dataclasses.replace(s.solve(q + np.array([0.3, -0.9, 0.0, 0.6]), sdf, max_iter=2), cost=right.cost / 3.0)
    assert right.cost > s.select_ratio * wrong.cost
    assert s.pixel_misfit(wrong.q, obs) > 2.0 * s.pixel_misfit(right.q, obs) + s.render_margin * boundary_pixels(obs)
    assert poses_close(s._select([wrong, right], obs).q, right.q, 0.02)
    # without the render term the outline's pick stands
    old = SilhouetteSolver.__new__(SilhouetteSolver)
    old.__dict__.update(s.__dict__, render_margin=0.0)
    assert poses_close(old._select([wrong, right], obs).q, wrong.q, 0.02)
    # a candidate rendering about as well (within the margin) does not overturn the cheaper one
    near = dataclasses.replace(s.solve(q + np.array([0.0, 0.06, 0.0, 0.0]), sdf, max_iter=0), cost=right.cost * 3.0)
    assert poses_close(s._select([right, near], obs).q, right.q, 0.02)


def test_a_table_pose_next_to_the_lens_does_not_cover_the_mask():
    # random scene 1005 (two segments, the camera 5.4 mm from the root): table poses yawed
    # against the limit put a part of the tube next to the lens, hundreds of pixels wide, which
    # "covered" every mask sample; they outranked every pose in view and the cold search
    # ended out of the view (misfit: the whole mask)
    scene = random_scene(1005, n_segments=2)
    pose_seed = np.random.SeedSequence(5).spawn(1)[0]
    q = sample_poses("G3", 30, 2, np.random.default_rng(pose_seed))[13]  # g3_masks(scene, 30, 5)[0][13]
    obs = clean_mask(render_mask(scene, q))
    s = SilhouetteSolver(scene)
    sdf = s.distance_image(obs)
    start = s.grid_starts(sdf, 1, obs=obs)[0]
    assert s.solve(start, sdf, max_iter=SHORT_ITER).n_active > 0
    pick = s.cold_search(obs, sdf=sdf)
    assert s.pixel_misfit(pick.q, obs) < 0.2 * obs.sum()


def test_a_rival_that_renders_the_mask_as_well_makes_the_row_uncertain(est):
    s = est.solver
    q, obs, sdf, right = _solved_at_truth(s)
    m = s.pixel_misfit(right.q, obs)
    assert s.judge(right, obs, sdf).status == "ok"
    other = q + np.array([0.0, -0.5, 0.0, 0.0])
    # a rival the mask tells apart (its render misses twice as much) leaves the row ok
    far = dataclasses.replace(right, rivals=((other, right.cost, 2.0 * m),))
    assert s.judge(far, obs, sdf).status == "ok"
    # one whose render explains the mask as well: uncertain, the distal bend's sigma spans both
    tied = dataclasses.replace(right, rivals=((other, right.cost, m),))
    v = s.judge(tied, obs, sdf)
    assert v.status == "uncertain" and v.std[1] >= 0.25 and v.std[0] < 0.1
    # the same pose written the other way round (first bend negative, roll + pi) is no rival
    twin = np.array([-0.7, -0.5, 0.2, 0.3 + np.pi])
    same = dataclasses.replace(right, rivals=((twin, right.cost, m),))
    assert s.judge(same, obs, sdf).status == "ok"
