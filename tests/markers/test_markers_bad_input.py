"""Frames that cannot be solved become failed rows with a reason, never exceptions."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.markers.estimator import ChainEstimator, MarkerFrame, PerMarkerEstimator
from poseflex_classic.markers.render import MarkerRenderer


@pytest.fixture(scope="module")
def frame(renderer22, q_home):
    return renderer22.render(q_home, rng=11)


@pytest.mark.parametrize("cls", [ChainEstimator, PerMarkerEstimator])
def test_no_markers(robot22, cls):
    img = np.full((960, 1280), 128, np.uint8)
    res = cls(robot22).safe_estimate(MarkerFrame("x", img))
    assert not res.ok and res.status == "no-markers" and res.q is None


@pytest.mark.parametrize("cls", [ChainEstimator, PerMarkerEstimator])
def test_wrong_image_size(robot22, frame, cls):
    res = cls(robot22).safe_estimate(MarkerFrame("x", frame[:480, :640]))
    assert res.status == "image-size 640x480 != 1280x960"


def test_only_base_markers(robot22, q_home):
    base_only = robot22.replace(markers=tuple(m for m in robot22.markers if m.link == 0))
    img = MarkerRenderer(base_only).render(q_home, rng=2)
    res = ChainEstimator(robot22).safe_estimate(MarkerFrame("x", img))
    assert res.status == "only-base-markers" and res.markers == 2


def _paste_copy(true_corners, img, robot, q, marker_id, shift):
    uv = true_corners(robot, q, robot.T_cam_base, marker_id)
    u0, v0 = np.floor(uv.min(0)).astype(int) - 8
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 8
    out = img.copy()
    du, dv = shift
    out[v0 + dv : v1 + dv, u0 + du : u1 + du] = img[v0:v1, u0:u1]
    return out


def test_duplicate_id_that_kinematics_cannot_settle_fails(robot22, frame, q_home, true_corners):
    # marker 5 is the only marker on link 3: with two copies, q_3 has no trustworthy evidence
    img = _paste_copy(true_corners, frame, robot22, q_home, 5, (200, 250))
    est = ChainEstimator(robot22)
    assert 5 in est.detect(img).duplicates
    res = est.safe_estimate(MarkerFrame("x", img))
    assert not res.ok and res.status == "duplicate-id 5"
    assert (
        PerMarkerEstimator(robot22).safe_estimate(MarkerFrame("x", img)).status == "duplicate-id 5"
    )


def test_duplicate_id_resolved_by_kinematics(robot22, frame, q_home, true_corners):
    img = _paste_copy(true_corners, frame, robot22, q_home, 3, (-260, 250))
    est = ChainEstimator(robot22)
    assert 3 in est.detect(img).duplicates
    res = est.safe_estimate(MarkerFrame("x", img))
    assert res.ok
    assert np.rad2deg(np.abs(res.q - q_home)).max() < 0.5


def test_unreadable_frame_keeps_its_reason(robot22):
    res = ChainEstimator(robot22).safe_estimate(MarkerFrame("x", None, error="unreadable-image"))
    assert res.status == "unreadable-image"


def test_sixteen_bit_image_is_a_failed_row(robot22, frame):
    res = ChainEstimator(robot22).safe_estimate(MarkerFrame("x", frame.astype(np.uint16) * 256))
    assert res.status == "image-dtype uint16"
