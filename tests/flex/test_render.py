import csv

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import cast_rays, render_coverage, render_frame, render_mask
from poseflex_classic.flex.sim.simulate import write_dataset

from .spec_reference import ray_hits, reference_mask

SCENE = default_scene()
ARM_DOC = {"proximal_length": 5.0, "segment_lengths": [18.0, 16.0], "tip_length": 6.0, "radius": 2.0}
POSES = [(0.0, 0.0, 0.0, 0.0), (0.6, 0.45, 0.1, 1.0), (1.1, -0.9, -0.25, -2.2)]


def _boundary_band(mask, width=2):
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, k) - cv2.erode(m, k)).astype(bool)


def _reference_coverage(q, xs, ys, sub=8):
    """The independent ray caster's coverage of pixels ``(xs, ys)``, ``sub`` x ``sub`` rays each."""
    cam = SCENE.camera
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    cov = np.zeros(len(xs))
    for dy in offs:
        for dx in offs:
            cov += ray_hits(
                cam.K, cam.dist, SCENE.T_cam_robot, ARM_DOC, q, np.column_stack([xs + dx, ys + dy]), step=0.05
            )
    return cov / (sub * sub)


@pytest.mark.parametrize("q", POSES)
def test_mask_boundary_within_a_quarter_pixel_of_independent_ray_caster(q):
    mask = render_mask(SCENE, q)
    band = _boundary_band(mask)
    ys, xs = np.nonzero(band)
    pick = np.random.default_rng(0).choice(len(xs), size=min(600, len(xs)), replace=False)
    ys, xs = ys[pick], xs[pick]
    cov = _reference_coverage(q, xs, ys)
    ours = mask[ys, xs]
    # a pixel the reference covers by >= 3/4 must be in the mask, one covered by <= 1/4 must not:
    # along a locally straight edge that bounds the boundary error by a quarter pixel
    assert np.all(ours[cov >= 0.75])
    assert not np.any(ours[cov <= 0.25])
    assert band.sum() > 200  # the check saw a real boundary


def test_coverage_has_no_bias_against_independent_ray_caster():
    # OpenCV's polygon fill sets pixels within half a pixel of the polygon; uncorrected, the
    # coverage of the pixels along the boundary ran 0.045 above the reference (-0.001 now)
    q = POSES[1]
    cov = render_coverage(SCENE, q)
    band = _boundary_band(cov >= 0.5, width=1)
    ys, xs = np.nonzero(band)
    pick = np.random.default_rng(1).choice(len(xs), size=min(400, len(xs)), replace=False)
    ys, xs = ys[pick], xs[pick]
    ref = _reference_coverage(q, xs, ys)
    bias = float(np.mean(cov[ys, xs] - ref))
    assert abs(bias) < 0.015, bias


def test_coverage_is_anti_aliased_and_consistent():
    cov = render_coverage(SCENE, POSES[1])
    assert cov.min() == 0.0 and cov.max() == 1.0
    partial = (cov > 0) & (cov < 1)
    assert partial.sum() > 100
    assert np.array_equal(render_mask(SCENE, POSES[1]), cov >= 0.5)


def test_depth_matches_geometry_on_the_straight_arm():
    # the straight arm's axis is the line x = 0, y = 4.5, z = 2 + s in the camera frame; a ray
    # through the top of the tube meets it where y = 4.5 - r
    cam = SCENE.camera
    z = 30.0
    p = np.array([[0.0, 4.5 - 2.0, z]])
    from poseflex_classic.camera import project_points

    uv = project_points(cam, p)
    d, n, _s = cast_rays(SCENE, [0, 0, 0, 0], uv - [0, -0.01])
    assert d[0] == pytest.approx(z, abs=0.3)
    np.testing.assert_allclose(n[0], [0, -1, 0], atol=0.05)


def test_frame_image_is_plausible():
    f = render_frame(SCENE, POSES[1], rng=3)
    assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    arm = f.image[f.mask].astype(float)
    tissue = f.image[~f.mask & (f.depth == 0)].astype(float)
    # tissue is reddish, the arm grey
    assert tissue[:, 0].mean() > 1.4 * tissue[:, 2].mean()
    assert abs(arm[:, 0].mean() - arm[:, 2].mean()) < 0.15 * arm.mean()
    assert np.all(f.depth[f.mask & (f.depth > 0)] > 0)
    assert (f.depth > 0).sum() >= 0.95 * f.mask.sum()
    g = render_frame(SCENE, POSES[1], rng=3)
    assert np.array_equal(f.image, g.image)


def test_simulated_dataset_re_renders_under_independent_spec_implementation(tmp_path):
    out = write_dataset(tmp_path / "ds", group="G3", n=2, seed=5)
    scene = yaml.safe_load((out / "scene.yaml").read_text())
    cam = yaml.safe_load((out / scene["camera"]).read_text())
    K = np.array(cam["camera_matrix"]["data"]).reshape(3, 3)
    dist = np.array(cam["distortion_coefficients"]["data"])
    size = (cam["image_width"], cam["image_height"])
    with (out / "poses.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2
    for row in rows:
        q = [float(row[k]) for k in ("bend_1", "bend_2", "yaw", "roll")]
        mask = cv2.imread(str(out / "masks" / f"{row['frame']}.png"), cv2.IMREAD_UNCHANGED) == 255
        ys, xs = np.nonzero(mask)
        roi = (max(xs.min() - 20, 0), max(ys.min() - 20, 0), min(xs.max() + 20, size[0]), min(ys.max() + 20, size[1]))
        ref = np.zeros(mask.shape, bool)
        ref[roi[1] : roi[3], roi[0] : roi[2]] = reference_mask(K, dist, size, scene["T_cam_robot"], scene["arm"], q, roi) >= 0.5
        ref, mask = ref[::2, ::2], mask[::2, ::2]  # every other pixel: the same IoU, a quarter of the work
        iou = (ref & mask).sum() / (ref | mask).sum()
        assert iou >= 0.97
        assert ref.sum() == pytest.approx(mask.sum(), rel=0.02)


@settings(max_examples=15, deadline=None)
@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-0.3, 0.3), st.floats(-3.1, 3.1))
def test_coarse_mask_equals_single_sample_coverage(a, b, g, d):
    from poseflex_classic.flex.sim.render import render_coverage, render_mask_coarse

    scene = default_scene()
    q = np.array([a, b, g, d])
    full = render_coverage(scene, q, supersample=1, n_rim=16, step_mm=1.0) >= 0.5
    np.testing.assert_array_equal(render_mask_coarse(scene, q, n_rim=16, step_mm=1.0), full)


def _cast_rays_direct(scene, q, uv, grow):
    """The ray cast without the ray cache or the disc boxes: every ray against every disc."""
    from poseflex_classic.camera import undistort_points
    from poseflex_classic.flex.sim.render import tube_discs

    centres, frames, s = tube_discs(scene, q)
    tang = frames[:, :, 0]
    r = scene.arm.radius + grow
    d = np.column_stack([undistort_points(scene.camera, uv), np.ones(len(uv))])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("kj,kj->k", centres, tang)[None, :] / (d @ tang.T)
        dist2 = t * t * np.sum(d * d, axis=1)[:, None] - 2.0 * t * (d @ centres.T) + np.sum(centres**2, axis=1)[None, :]
    tt = np.where((dist2 <= r * r) & (t > 0.05) & np.isfinite(t), t, np.inf)
    k = np.argmin(tt, axis=1)
    depth = tt[np.arange(len(d)), k]
    hit = np.isfinite(depth)
    return np.where(hit, depth, np.nan), np.where(hit, s[k], np.nan)


@pytest.mark.parametrize("which", [0, 1, 2])
def test_cached_rays_and_disc_boxes_equal_a_direct_cast(which):
    # the cast takes each pixel's ray from a per-camera cache and tests each block of pixels only
    # against the discs whose box it meets: the hits must be those of every ray against every disc
    from poseflex_classic.flex.sim import render
    from poseflex_classic.flex.sim.random_scene import random_scene

    scene = SCENE if which == 0 else random_scene(40 + which)
    n = scene.arm.n_segments
    rng = np.random.default_rng(which)
    render._RAY_CACHE.clear()
    for _ in range(2):  # the second pose meets a cache filled in part by the first
        q = np.concatenate([rng.uniform(-1.2, 1.2, n), rng.uniform(-0.3, 0.3, 1), rng.uniform(-3, 3, 1)])
        cov = render_coverage(scene, q)
        ys, xs = np.nonzero(cov > 0)
        H, W = scene.camera.shape
        far = rng.integers([0, 0], [W, H], (300, 2))  # pixels anywhere, the arm's or not
        uv = np.vstack([np.column_stack([xs, ys]), far]).astype(float)
        uv = uv[rng.permutation(len(uv))]  # not in row order
        d, nrm, s_hit = cast_rays(scene, q, uv, grow=0.25)
        d_ref, s_ref = _cast_rays_direct(scene, q, uv, 0.25)
        assert np.isfinite(d_ref).sum() > 0.9 * len(xs)
        np.testing.assert_array_equal(d, d_ref)
        np.testing.assert_array_equal(s_hit, s_ref)
        assert np.array_equal(np.isnan(nrm[:, 0]), np.isnan(d))
    from poseflex_classic.camera import undistort_points

    np.testing.assert_array_equal(render._pixel_rays(scene.camera, uv), undistort_points(scene.camera, uv))
    sub = uv[:50] + 0.3  # sub-pixel positions are undistorted directly
    np.testing.assert_array_equal(render._pixel_rays(scene.camera, sub), undistort_points(scene.camera, sub))
