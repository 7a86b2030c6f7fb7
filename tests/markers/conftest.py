"""Shared fixtures for the serial-arm (marker) tests: small, fast synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.markers.robot import default_robot


@pytest.fixture(scope="session")
def robot22():
    """The default arm with 22 mm markers at 60 cm and a known camera pose."""
    return default_robot(22.0, 600.0, known_base=True)


@pytest.fixture(scope="session")
def renderer22(robot22):
    from poseflex_classic.markers.render import MarkerRenderer

    return MarkerRenderer(robot22, supersample=3)


@pytest.fixture(scope="session")
def q_home():
    return np.deg2rad([10.0, 45.0, -60.0])


@pytest.fixture(scope="session")
def true_corners():
    """``true_corners(robot, q, T_cam_base, marker_id)``: projected corners ``(4, 2)``."""
    return _true_corners


def _true_corners(robot, q, T_cam_base, marker_id):
    """Projected corners ``(4, 2)`` of one marker at joint angles ``q``."""
    from poseflex_classic.camera import project_points

    m = robot.marker(marker_id)
    L = robot.fkine_links(q)
    P = (L[m.link] @ np.c_[m.corners, np.ones(4)].T).T[:, :3]
    return project_points(robot.camera, P, T_cam_base)
