"""The numpy lens model and rotation helpers against OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from poseflex_classic.markers.geometry import exp_so3, mean_rotation, project, rotation_angle


@settings(max_examples=40, deadline=None)
@given(
    k=st.lists(st.floats(-0.3, 0.3), min_size=5, max_size=5),
    seed=st.integers(0, 2**31 - 1),
)
def test_project_matches_cv2(k, seed):
    rng = np.random.default_rng(seed)
    K = np.array([[900.0, 0.0, 640.0], [0.0, 880.0, 480.0], [0.0, 0.0, 1.0]])
    dist = np.array(k) * [1, 1, 0.05, 0.05, 1]
    P = np.c_[rng.uniform(-150, 150, (20, 2)), rng.uniform(400, 900, 20)]
    ref, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(project(K, dist, P), ref.reshape(-1, 2), atol=1e-6)


def test_project_rational_model_matches_cv2():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    dist = np.array([0.1, -0.05, 0.001, -0.002, 0.01, 0.05, -0.01, 0.002])
    P = np.array([[10.0, -20.0, 100.0], [-30.0, 25.0, 120.0]])
    ref, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(project(K, dist, P), ref.reshape(-1, 2), atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(w=st.lists(st.floats(-1.8, 1.8), min_size=3, max_size=3))
def test_exp_so3_matches_rodrigues(w):
    w = np.array(w)
    np.testing.assert_allclose(exp_so3(w), cv2.Rodrigues(w)[0], atol=1e-9)
    assert abs(rotation_angle(exp_so3(w)) - np.linalg.norm(w)) < 1e-7


def test_mean_rotation_of_symmetric_perturbations_is_the_centre():
    R0 = exp_so3(np.array([0.3, -0.2, 1.0]))
    d = 0.05
    Rs = [R0 @ exp_so3(np.array(v) * d) for v in ([1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0])]
    assert rotation_angle(mean_rotation(Rs).T @ R0) < 1e-6
