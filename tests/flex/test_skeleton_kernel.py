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
