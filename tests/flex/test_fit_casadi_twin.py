"""The fit's CasADi twin of the geometry against the one numeric version of each piece.

The silhouette model (:mod:`poseflex_classic.flex.fit.casadi_model`) writes the kinematics and
the lens model symbolically, for its Jacobian; here both are checked equal to
:func:`poseflex_classic.flex.model.arm.arm_frames` and :func:`poseflex_classic.camera.project_points`
on random poses, arms, lenses and points.
"""

import casadi as ca
import numpy as np
import pytest

from poseflex_classic.camera import Camera, project_points
from poseflex_classic.flex.fit.casadi_model import arm_points_symbolic, project_symbolic
from poseflex_classic.flex.model.arm import ArmConfig, arm_frames
from poseflex_classic.flex.model.scene import default_scene

SCENE = default_scene()


def _random_arm(rng, n):
    return ArmConfig(
        segment_lengths=tuple(rng.uniform(5.0, 30.0, n)),
        proximal_length=float(rng.uniform(0.0, 10.0)),
        tip_length=float(rng.uniform(0.0, 8.0)),
        radius=2.0,
    )


def _random_poses(rng, arm, k):
    n = arm.n_segments
    q = np.column_stack(
        [rng.uniform(-arm.bend_limit, arm.bend_limit, (k, n)), rng.uniform(-1.5, 1.5, k), rng.uniform(-4, 4, k)]
    )
    q[0, :n] = 0.0  # straight
    q[1, :n] = 1e-7  # below the symbolic sinc's series switch
    q[2, :n] = rng.choice([-1, 1], n) * 1.1e-3  # just above it
    return q


@pytest.mark.parametrize("n", [1, 2, 3])
def test_symbolic_kinematics_equal_the_numeric_ones(n):
    rng = np.random.default_rng(n)
    arm = SCENE.arm if n == 2 else _random_arm(rng, n)
    s = np.concatenate([np.linspace(0.0, arm.length, 17), rng.uniform(0.0, arm.length, 8)])
    q = ca.SX.sym("q", n + 2)
    pts, tans = arm_points_symbolic(arm, q, s)
    fk = ca.Function("fk", [q], [ca.horzcat(*pts), ca.horzcat(*tans)])
    for qk in _random_poses(rng, arm, 40):
        P, T = (np.asarray(a).T for a in fk(qk))
        P_ref, F_ref = arm_frames(arm, qk, s)
        np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-9)  # mm
        np.testing.assert_allclose(T, F_ref[:, :, 0], rtol=0, atol=1e-12)  # unit tangents


def _random_camera(rng, n_dist):
    f = rng.uniform(250.0, 900.0)
    K = np.array(
        [[f, 0.0, rng.uniform(300, 340)], [0.0, f * rng.uniform(0.98, 1.02), rng.uniform(220, 260)], [0, 0, 1]]
    )
    d = np.zeros(n_dist)
    d[:4] = [rng.uniform(-0.35, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-2e-3, 2e-3), rng.uniform(-2e-3, 2e-3)]
    if n_dist >= 5:
        d[4] = rng.uniform(-0.02, 0.02)
    if n_dist >= 8:
        d[5:8] = rng.uniform(-0.05, 0.05, 3)
    if n_dist >= 12:
        d[8:12] = rng.uniform(-1e-3, 1e-3, 4)
    return Camera(K, d, 640, 480)


@pytest.mark.parametrize("n_dist", [4, 5, 8, 12])
def test_symbolic_projection_equals_project_points(n_dist):
    rng = np.random.default_rng(10 + n_dist)
    X = ca.SX.sym("X", 3)
    for _ in range(5):
        cam = _random_camera(rng, n_dist)
        uv, _, _ = project_symbolic(cam, X)
        proj = ca.Function("proj", [X], [uv])
        # points inside the lens model's monotonic range (beyond it the twin saturates on purpose)
        r = 0.95 * cam.max_valid_radius() * np.sqrt(rng.uniform(0.0, 1.0, 200))
        a = rng.uniform(-np.pi, np.pi, 200)
        z = rng.uniform(20.0, 400.0, 200)
        P = np.column_stack([r * np.cos(a) * z, r * np.sin(a) * z, z])
        got = np.asarray(proj.map(len(P))(P.T)).T
        np.testing.assert_allclose(got, project_points(cam, P), rtol=0, atol=1e-9)  # px


def test_scene_camera_projection_of_the_arm_equals_project_points():
    rng = np.random.default_rng(3)
    arm, cam, T = SCENE.arm, SCENE.camera, SCENE.T_cam_robot
    s = np.linspace(0.0, arm.length, 20)
    q = ca.SX.sym("q", arm.n_segments + 2)
    pts, _ = arm_points_symbolic(arm, q, s)
    R, t = T[:3, :3], T[:3, 3]
    uv = [project_symbolic(cam, ca.DM(R) @ p + ca.DM(t))[0] for p in pts]
    f = ca.Function("uv", [q], [ca.horzcat(*uv)])
    r2max = cam.max_valid_radius() ** 2
    checked = 0
    for qk in _random_poses(rng, arm, 30):
        P, _ = arm_frames(arm, qk, s)
        Pc = P @ R.T + t
        # in front of the camera and inside the lens model's monotonic range, where the twin
        # does not saturate on purpose
        ok = (Pc[:, 2] > 1.0) & (np.sum((Pc[:, :2] / Pc[:, 2:]) ** 2, axis=1) < 0.95 * r2max)
        ref = project_points(cam, P, T)
        np.testing.assert_allclose(np.asarray(f(qk)).T[ok], ref[ok], rtol=0, atol=1e-9)
        checked += ok.sum()
    assert checked > 300
