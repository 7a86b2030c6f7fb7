"""The skeleton fit's compiled twins against the one numeric version of each piece of geometry.

numba needs its own copies of the PCC kinematics, the lens distortion and the bilinear lookup
(:mod:`poseflex_classic.flex.skeleton._kernel`); each must agree with
:func:`poseflex_classic.flex.model.arm.arm_frames`, :func:`poseflex_classic.camera.project_points`
(OpenCV) and ``scipy.ndimage.map_coordinates`` to rounding, on random inputs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from poseflex_classic.camera import Camera, project_points
from poseflex_classic.flex.model.arm import ArmConfig, arm_frames
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.skeleton._kernel import backbone_points, bilinear, project_point
from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator
from poseflex_classic.flex.skeleton.tube import lookup

SCENE = default_scene()


def _samples(arm, s):
    part = arm.part_of(s)
    return arm.part_lengths.astype(float), part.astype(np.int64), s - arm.part_starts[part]


@pytest.mark.parametrize(
    "arm",
    [SCENE.arm, ArmConfig((12.0, 9.0, 7.0), proximal_length=0.0, tip_length=3.0, radius=1.5)],
    ids=["scene", "three-segments"],
)
def test_compiled_kinematics_match_arm_frames(arm):
    rng = np.random.default_rng(0)
    n = arm.n_segments
    s = np.concatenate([[0.0, arm.length], rng.uniform(0.0, arm.length, 40)])
    args = _samples(arm, s)
    poses = [np.zeros(n + 2), np.r_[np.full(n, 1e-8), 0.1, -0.2]]  # straight, and the sinc limit
    poses += [np.r_[rng.uniform(-1.8, 1.8, n), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)] for _ in range(30)]
    for q in poses:
        np.testing.assert_allclose(backbone_points(q, *args), arm_frames(arm, q, s)[0], rtol=0, atol=1e-10)


def test_compiled_projection_matches_opencv():
    rng = np.random.default_rng(1)
    for _ in range(20):
        dist = np.r_[rng.normal(0, 0.2, 2), rng.normal(0, 0.01, 2), rng.normal(0, 0.05, 4)]
        cam = Camera(K=np.array([[rng.uniform(200, 600), 0, 320], [0, rng.uniform(200, 600), 240], [0, 0, 1.0]]), dist=dist)
        P = np.column_stack([rng.uniform(-20, 20, (50, 2)), rng.uniform(10, 80, 50)])
        uv = np.array([project_point(*p, cam.K, cam.dist) for p in P])
        np.testing.assert_allclose(uv, project_points(cam, P), rtol=0, atol=1e-7)


def test_compiled_bilinear_matches_map_coordinates():
    rng = np.random.default_rng(2)
    field = rng.normal(0.0, 5.0, (23, 31))
    H, W = field.shape
    u = rng.uniform(-3.0, W + 3.0, 500)  # some beyond the field: clamped
    v = rng.uniform(-3.0, H + 3.0, 500)
    ref = map_coordinates(field, [np.clip(v, 0, H - 1.000001), np.clip(u, 0, W - 1.000001)], order=1)
    np.testing.assert_allclose([bilinear(field, a, b) for a, b in zip(u, v, strict=True)], ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lookup(field, u, v), ref, rtol=0, atol=0)
    inside = (u >= 0) & (u <= W - 1.000001) & (v >= 0) & (v <= H - 1.000001)
    plain = map_coordinates(field, [v[inside], u[inside]], order=1)
    np.testing.assert_allclose(lookup(field, u[inside], v[inside]), plain, rtol=0, atol=0)


def test_compiled_render_check_matches_the_rendered_mask():
    # the render check without an image (RenderCheck, _kernel.render_counts) against the
    # reference through render_mask_coarse: both are renders of the same rim hulls, so their
    # counts against the exact mask differ by the coarse renders' own noise (a few per cent of
    # the outline), and the render's area agrees to well under one per cent
    from poseflex_classic.flex.model.scales import scene_scales
    from poseflex_classic.flex.sim.random_scene import random_scene
    from poseflex_classic.flex.sim.render import render_mask, render_mask_coarse
    from poseflex_classic.flex.skeleton.judge import RenderCheck, render_split

    scene = random_scene(1003)  # k1 < 0: the distortion matters
    rp = scene_scales(scene).radius_px
    rc = RenderCheck(scene, radius_px=rp)
    rng = np.random.default_rng(5)
    for _ in range(4):
        q = np.concatenate([rng.uniform(0.1, 1.2, 1), rng.uniform(-1.0, 1.0, scene.arm.n_segments - 1), rng.uniform(-0.3, 0.3, 1), rng.uniform(-np.pi, np.pi, 1)])
        exact = render_mask(scene, q)
        a, b = render_split(scene, q, exact, radius_px=rp), rc.split(q, exact)
        assert a[2] == b[2]
        assert abs(a[0] - b[0]) < 0.1 * a[2] and abs(a[1] - b[1]) < 0.1 * a[2], (a, b)
        assert b[0] + b[1] < 0.3 * b[2]  # the pose's own mask: a fraction of a pixel per outline pixel
        n_rim = int(max(16, np.ceil(np.pi * np.sqrt(2.0 * rp))))
        area = render_mask_coarse(scene, q, n_rim=n_rim, step_mm=0.5 * scene.arm.radius).sum()
        empty = np.zeros_like(exact)
        assert abs(rc.split(q, empty)[1] - area) < 0.01 * area
        # a pose elsewhere misses its pixels
        far = q.copy()
        far[0] += 0.6
        assert sum(rc.split(far, exact)[:2]) > 0.5 * a[2]


def test_chain_search_alone_finds_the_pose_of_its_mask():
    # the chain search over the joint limits is the only start here (no closed-form start, no
    # hops): its starts lead the tube fit to the pose whose mask it was given, on a two- and a
    # three-segment scene (the tube-cost grid, search="grid", misses all three by 20-120 deg)
    from poseflex_classic.flex.base import FlexFrame
    from poseflex_classic.flex.eval.metrics import flex_errors_deg
    from poseflex_classic.flex.sim.random_scene import random_scene
    from poseflex_classic.flex.sim.render import render_mask

    for seed, q in [(1002, [0.7, -0.6, 0.2, 1.0]), (1003, [0.9, 0.3, -0.2, 2.0]), (1005, [0.5, 0.8, -0.7, -0.1, -2.0])]:
        scene = random_scene(seed)
        est = SkeletonEstimator(scene, lift_start=False, hops=())
        res = est.estimate(FlexFrame("c", mask=render_mask(scene, q)))
        assert res.pose is not None
        e = flex_errors_deg([q], [res.pose.as_array()])[0]
        assert np.all(e < 3.0), (seed, e.round(2))
