"""Per-marker IPPE + LM and the kinematic-chain fit on synthetic corners with known noise."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.markers.chain import fit_chain
from poseflex_classic.markers.estimator import ChainEstimator, MarkerFrame, PerMarkerEstimator
from poseflex_classic.markers.geometry import rotation_angle
from poseflex_classic.markers.permarker import joint_angles_per_marker, marker_poses
from poseflex_classic.markers.pnp import solve_marker_pose

SIGMA = 0.1  # px of corner noise


def _observe(true_corners, robot, q, T, rng, ids=None, sigma=SIGMA):
    ids = robot.marker_ids if ids is None else ids
    return {i: true_corners(robot, q, T, i) + rng.normal(0, sigma, (4, 2)) for i in ids}


def test_ippe_keeps_both_solutions_and_recovers_the_pose(robot22, q_home, true_corners):
    rng = np.random.default_rng(0)
    T = robot22.T_cam_base
    m = robot22.marker(3)
    T_true = T @ robot22.fkine_links(q_home)[m.link] @ m.T_link_marker
    uv = true_corners(robot22, q_home, T, 3) + rng.normal(0, SIGMA, (4, 2))
    pose = solve_marker_pose(uv, m.size, robot22.camera, 3)
    assert pose.T_cam_marker.shape == (2, 4, 4)
    assert pose.errors[0] <= pose.errors[1] and pose.ratio >= 1.0
    assert pose.errors[0] < 3 * SIGMA
    # depth of a 22 mm marker at 60 cm from 0.1 px noise: well under 3 mm; in-plane under 0.5 mm
    dt = pose.best[:3, 3] - T_true[:3, 3]
    assert abs(dt[2]) < 3.0 and np.linalg.norm(dt[:2]) < 0.5
    assert np.rad2deg(rotation_angle(pose.best[:3, :3].T @ T_true[:3, :3])) < 3.0


def test_per_marker_angles_from_exact_corners(robot22, q_home, true_corners):
    rng = np.random.default_rng(1)
    obs = _observe(true_corners, robot22, q_home, robot22.T_cam_base, rng, sigma=0.0)
    q, _ = joint_angles_per_marker(robot22, marker_poses(robot22, obs), robot22.T_cam_base)
    np.testing.assert_allclose(q, q_home, atol=np.deg2rad(0.05))


@pytest.mark.parametrize("free_base", [False, True])
def test_chain_fit_recovers_q_within_its_covariance(robot22, free_base, true_corners):
    rng = np.random.default_rng(2)
    q_true = np.deg2rad([-20.0, 60.0, -80.0])
    T = robot22.T_cam_base
    obs = _observe(true_corners, robot22, q_true, T, rng)
    start = q_true + np.deg2rad([8.0, -6.0, 10.0])
    if free_base:
        T0 = T.copy()
        T0[:3, 3] += [2.0, -1.0, 4.0]
        fit = fit_chain(robot22, obs, start, T_cam_base0=T0)
    else:
        fit = fit_chain(robot22, obs, start, T_cam_base=T)
    err = np.abs(fit.q - q_true)
    std = np.sqrt(np.diag(fit.cov_q))
    assert fit.success
    assert np.all(err < np.deg2rad(0.2))
    assert np.all(err < 5 * std + 1e-9)
    assert np.all(std < np.deg2rad(0.5))
    assert fit.rms_px == pytest.approx(SIGMA, rel=0.5)
    if free_base:
        assert np.linalg.norm(fit.T_cam_base[:3, 3] - T[:3, 3]) < 2.0


def test_chain_fit_respects_joint_limits(robot22, true_corners):
    rng = np.random.default_rng(4)
    q_true = np.deg2rad([0.0, 45.0, -60.0])
    obs = _observe(true_corners, robot22, q_true, robot22.T_cam_base, rng)
    tight = robot22.replace(q_max=np.deg2rad([90.0, 40.0, 10.0]))  # truth outside the box
    fit = fit_chain(tight, obs, np.deg2rad([0.0, 30.0, -60.0]), T_cam_base=tight.T_cam_base)
    assert fit.q[1] <= np.deg2rad(40.0) + 1e-9


def test_estimators_on_rendered_frames(robot22, renderer22):
    """End to end at 22 mm / 60 cm with the base measured from its markers."""
    rng = np.random.default_rng(5)
    Q = np.deg2rad(
        np.c_[rng.uniform(-30, 30, 3), rng.uniform(20, 70, 3), rng.uniform(-100, -30, 3)]
    )
    frames = [MarkerFrame(str(k), renderer22.render(q, rng=k)) for k, q in enumerate(Q)]
    robot = robot22.replace(T_cam_base=None)
    chain = list(ChainEstimator(robot).estimate_sequence(frames))
    per = list(PerMarkerEstimator(robot).estimate_sequence(frames))
    assert all(r.ok for r in chain)
    e_chain = np.rad2deg(np.abs(np.array([r.q for r in chain]) - Q))
    assert e_chain.max() < 1.0
    ee = np.linalg.norm(np.array([r.ee for r in chain]) - robot.ee_position(Q), axis=1)
    assert ee.max() < 3.0
    ok = [k for k, r in enumerate(per) if r.ok]
    assert ok
    e_per = np.rad2deg(np.abs(np.array([per[k].q for k in ok]) - Q[ok]))
    assert e_chain.mean() < e_per.mean()  # the chain fit is the better method
    assert np.all([r.std is not None and np.all(np.isfinite(r.std)) for r in chain])
