"""Standard DH forward kinematics against elementary transforms (SPEC section 4)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poseflex_classic.markers.dh import dh_matrix, fkine, fkine_links

angle = st.floats(-np.pi, np.pi, allow_nan=False)
length = st.floats(-200.0, 200.0, allow_nan=False)


def Rz(t):
    c, s = np.cos(t), np.sin(t)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def Rx(t):
    c, s = np.cos(t), np.sin(t)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def Tz(d):
    T = np.eye(4)
    T[2, 3] = d
    return T


def Tx(a):
    T = np.eye(4)
    T[0, 3] = a
    return T


@settings(max_examples=60, deadline=None)
@given(theta=angle, d=length, a=length, alpha=angle)
def test_dh_matrix_is_the_product_of_elementary_transforms(theta, d, a, alpha):
    expected = Rz(theta) @ Tz(d) @ Tx(a) @ Rx(alpha)
    np.testing.assert_allclose(dh_matrix(theta, d, a, alpha), expected, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    rows=st.lists(st.tuples(length, angle, length, angle), min_size=1, max_size=5),
    data=st.data(),
)
def test_fkine_chains_the_links_and_offsets(rows, data):
    dh = np.array(rows, dtype=float)
    q = np.array(data.draw(st.lists(angle, min_size=len(rows), max_size=len(rows))))
    T = np.eye(4)
    for (a, alpha, d, off), qi in zip(dh, q, strict=True):
        T = T @ Rz(qi + off) @ Tz(d) @ Tx(a) @ Rx(alpha)
    links = fkine_links(dh, q)
    assert links.shape == (len(rows) + 1, 4, 4)
    np.testing.assert_allclose(links[0], np.eye(4))
    np.testing.assert_allclose(links[-1], T, atol=1e-8)
    tool = Tx(12.5) @ Rx(0.3)
    np.testing.assert_allclose(fkine(dh, q, tool), T @ tool, atol=1e-8)


def test_fkine_is_vectorised_over_rows():
    rng = np.random.default_rng(3)
    dh = [[0.0, np.pi / 2, 60.0, 0.1], [80.0, 0.0, 0.0, 0.0], [70.0, 0.0, 0.0, -0.2]]
    Q = rng.uniform(-np.pi, np.pi, (7, 3))
    batch = fkine(dh, Q)
    assert batch.shape == (7, 4, 4)
    for k in range(7):
        np.testing.assert_allclose(batch[k], fkine(dh, Q[k]), atol=1e-12)


def test_planar_two_link_arm_matches_the_textbook_formula():
    l1, l2, q1, q2 = 80.0, 70.0, 0.4, -1.1
    p = fkine([[l1, 0.0, 0.0, 0.0], [l2, 0.0, 0.0, 0.0]], [q1, q2])[:3, 3]
    expected = [l1 * np.cos(q1) + l2 * np.cos(q1 + q2), l1 * np.sin(q1) + l2 * np.sin(q1 + q2), 0.0]
    np.testing.assert_allclose(p, expected, atol=1e-9)


def test_bad_shapes_raise_value_errors():
    with pytest.raises(ValueError, match="dh"):
        fkine_links(np.zeros((2, 3)), [0.0, 0.0])
    with pytest.raises(ValueError, match="q"):
        fkine_links(np.zeros((2, 4)), [0.0, 0.0, 0.0])
