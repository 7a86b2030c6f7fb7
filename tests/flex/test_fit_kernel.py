"""The silhouette fit's compiled kernels against plain numpy references and the renderer."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from poseflex_classic.flex.fit import _kernel as K
from poseflex_classic.flex.fit.solver import HULL_TOL_PX, SilhouetteSolver
from poseflex_classic.flex.mask import PAD_PX, clean_mask, mask_signed_distance
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask, render_mask_coarse

SCENE = default_scene()
H, W = SCENE.camera.shape

pose_st = st.tuples(st.floats(-1.6, 1.6), st.floats(-1.6, 1.6), st.floats(-0.6, 0.6), st.floats(-3.2, 3.2)).map(
    np.array
)


@pytest.fixture(scope="module")
def est():
    """The fit's solver (the kernels' caller)."""
    return SilhouetteSolver(SCENE)


# ---------------------------------------------------------------- numpy references


def _bilinear_ref(img, u, v):
    h, w = img.shape
    u = np.clip(u, 0.0, w - 1.001)
    v = np.clip(v, 0.0, h - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    f00, f01 = img[v0, u0], img[v0, u0 + 1]
    f10, f11 = img[v0 + 1, u0], img[v0 + 1, u0 + 1]
    val = (1 - b) * ((1 - a) * f00 + a * f01) + b * ((1 - a) * f10 + a * f11)
    return val, (1 - b) * (f01 - f00) + b * (f11 - f10), (1 - a) * (f10 - f00) + a * (f11 - f01)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(3, 40), st.integers(3, 40))
def test_bilinear_equals_scipy_map_coordinates_inside_the_clamp(seed, h, w):
    # the kernel's lookup against scipy's linear interpolation (value) and central differences
    # of it (gradient: the interpolant is linear along u and v inside a cell)
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(seed)
    img = rng.normal(0.0, 10.0, (h, w)).astype(np.float32)
    u = rng.uniform(0.0, w - 1.001, 50)
    v = rng.uniform(0.0, h - 1.001, 50)
    # away from cell edges by more than the difference step, so both sides share the cell
    u = np.clip(np.floor(u) + np.clip(u - np.floor(u), 0.01, 0.99), 0.0, w - 1.001)
    v = np.clip(np.floor(v) + np.clip(v - np.floor(v), 0.01, 0.99), 0.0, h - 1.001)
    got = np.array([K._bilinear(img, a, b) for a, b in zip(u, v, strict=True)])

    def ref(uu, vv):
        return map_coordinates(img.astype(float), [vv, uu], order=1, mode="nearest")

    np.testing.assert_allclose(got[:, 0], ref(u, v), rtol=0, atol=1e-9)
    e = 1e-6
    np.testing.assert_allclose(got[:, 1], (ref(u + e, v) - ref(u - e, v)) / (2 * e), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(got[:, 2], (ref(u, v + e) - ref(u, v - e)) / (2 * e), rtol=1e-6, atol=1e-4)


def _huber_ref(r, c):
    a = np.abs(r)
    return np.where(a <= c, 0.5 * r * r, c * (a - 0.5 * c))


def _capsule_ref(est, uv, half):
    """Every point against every capsule of the centre line, except its own neighbours."""
    M = est.model.n_samples
    c = uv[:, :M].T
    a, b = c[:-1], c[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, -1), 1e-9)
    rel = uv.T[:, None, :] - a[None]
    t = np.clip(np.sum(rel * ab[None], -1) / L2[None], 0, 1)
    d = rel - t[..., None] * ab[None]
    rad = (1 - t) * half[None, :-1] + t * half[None, 1:] - est.cover_margin_px
    own = np.concatenate([np.arange(M)] * 3 + [[M - 1]])
    seg = np.arange(M - 1)
    near = (seg[None] >= own[:, None] - 2) & (seg[None] <= own[:, None] + 1)
    return np.any((np.sum(d * d, -1) < np.maximum(rad, 0) ** 2) & ~near, axis=1)


def _residuals_ref(est, q, sdf, covered):
    uv, Juv, half, J_half, r2, z = est.model.unpack(est.evaluate(q))
    val, du, dv = _bilinear_ref(sdf, uv[0] + PAD_PX, uv[1] + PAD_PX)
    M = est.model.n_samples
    res = val.astype(float)
    J = du[:, None] * Juv[0::2] + dv[:, None] * Juv[1::2]
    inside = (uv[0] >= 0) & (uv[0] <= W - 1) & (uv[1] >= 0) & (uv[1] <= H - 1)
    # beyond the edge: charged past edge_slack times the distance beyond it (its farthest side)
    beyond = np.stack([-uv[0], uv[0] - (W - 1), -uv[1], uv[1] - (H - 1)])
    side = np.argmax(beyond, axis=0)
    d = beyond[side, np.arange(uv.shape[1])]
    out = ~inside
    sign = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])[side]  # d's gradient in (u, v)
    res[out] -= est.edge_slack * d[out]
    J[out] -= est.edge_slack * (sign[out, :1] * Juv[0::2][out] + sign[out, 1:] * Juv[1::2][out])
    one = covered | ~inside
    one[:M] |= one[M : 2 * M] | one[2 * M : 3 * M]
    free = ~one[:M]
    res[:M][free] += half[free]
    J[:M][free] += J_half[free]
    hinge = one & (res < 0)
    res[hinge] = 0.0
    J[hinge] = 0.0
    e = 0.5 * PAD_PX
    near = (uv[0] >= -e) & (uv[0] <= W - 1 + e) & (uv[1] >= -e) & (uv[1] <= H - 1 + e)
    ok = (z > 0.5) & (r2 < est.r2_max) & near
    act = ok.copy()
    act[:M] = ok[:M] & ok[M : 2 * M] & ok[2 * M : 3 * M]
    return res, J, act.astype(float)


# ---------------------------------------------------------------- tests


@settings(max_examples=25, deadline=None)
@given(q=pose_st, obs=pose_st)
def test_residuals_and_lm_pieces_match_numpy(est, q, obs):
    sdf = mask_signed_distance(render_mask_coarse(SCENE, obs))
    covered = est.covered(q)
    r = est.residuals(q, sdf, covered=covered)
    res, J, act = r.values, r.jacobian, r.active
    np.testing.assert_array_equal(r.covered, covered)
    res_r, J_r, act_r = _residuals_ref(est, q, sdf, covered)
    np.testing.assert_allclose(res, res_r, atol=1e-9)
    np.testing.assert_allclose(J, J_r, atol=1e-7)
    np.testing.assert_array_equal(act, act_r)
    c, w = est.huber_px, est.weights
    cost_r = np.sum(w * act_r * _huber_ref(res_r, c)) + est.inactive_charge * np.sum(w * (1 - act_r)) * 0.5 * c * c
    assert est.cost(res, act) == pytest.approx(cost_r, rel=1e-12, abs=1e-9)
    a = np.abs(res_r)
    wr = w * act_r * np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
    A, g = K.normal_equations(J, res, act, w, c)
    np.testing.assert_allclose(A, (J_r * wr[:, None]).T @ J_r, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g, J_r.T @ (wr * res_r), rtol=1e-9, atol=1e-9)
    lo, hi = est.lower, est.upper
    step = K.damped_step(A, g, 0.1, q, lo, hi)
    D = np.diag(np.diag(A)) * 0.1 + 1e-9 * np.eye(4)
    ref = np.clip(q - np.linalg.solve(A + D, g), lo, hi)
    np.testing.assert_allclose(step, ref, rtol=1e-7, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(q=pose_st)
def test_capsule_cover_matches_numpy(est, q):
    uv, _, half, _, _, _ = est.model.unpack(est.evaluate(q))
    np.testing.assert_array_equal(est.covered(q, exact=False), _capsule_ref(est, uv, half))


def _batch_ref(est, Q, sdf):
    """The grid's costs: capsule cover for every point, only the image's margin gating."""
    M, c, w = est.model.n_samples, est.huber_px, est.weights
    out = []
    for q in Q:
        uv, _, half, _, _, _ = est.model.unpack(est.evaluate(q))
        val = _bilinear_ref(sdf, uv[0] + PAD_PX, uv[1] + PAD_PX)[0]
        inside = (uv[0] >= 0) & (uv[0] <= W - 1) & (uv[1] >= 0) & (uv[1] <= H - 1)
        one = _capsule_ref(est, uv, half) | ~inside
        one[:M] |= ~inside[M : 2 * M] | ~inside[2 * M : 3 * M]
        val[:M] += np.where(one[:M], 0.0, half)
        val[one & (val < 0)] = 0.0
        e = 0.5 * PAD_PX
        near = (uv[0] >= -e) & (uv[0] <= W - 1 + e) & (uv[1] >= -e) & (uv[1] <= H - 1 + e)
        near[:M] &= near[M : 2 * M] & near[2 * M : 3 * M]
        out.append(np.sum(w * near * _huber_ref(val, c)) + np.sum(w * ~near) * 0.5 * c * c)
    return np.array(out)


def test_batch_costs_match_numpy(est):
    rng = np.random.default_rng(3)
    obs = np.array([0.6, -0.4, 0.1, 1.0])
    sdf = mask_signed_distance(clean_mask(render_mask(SCENE, obs)))
    Q = np.column_stack(
        [rng.uniform(-1.5, 1.5, 40), rng.uniform(-1.5, 1.5, 40), rng.uniform(-0.5, 0.5, 40), rng.uniform(-3, 3, 40)]
    )
    Q[0] = obs
    costs = est.score_poses(Q, sdf)
    np.testing.assert_allclose(costs, _batch_ref(est, Q, sdf), rtol=1e-6)
    assert np.argmin(costs) == 0


def test_hull_cover_agrees_with_the_rendered_mask(est):
    # the ring test of each edge point on the mask render_mask_coarse draws, against the hulls
    rng = np.random.default_rng(11)
    M = est.model.n_samples
    ring = est.cover_ring
    differ = total = hidden = 0
    for _ in range(60):
        q = np.array([rng.uniform(-1.6, 1.6), rng.uniform(-1.6, 1.6), rng.uniform(-0.6, 0.6), rng.uniform(-3.2, 3.2)])
        fast = est.covered(q, exact=True)[M:]
        uv = est.model.unpack(est.evaluate(q))[0][:, M:]
        m = render_mask_coarse(SCENE, q, n_rim=16, step_mm=1.0, grow_px=HULL_TOL_PX)
        u = np.rint(uv[0, :, None] + ring[:, 0]).astype(int)
        v = np.rint(uv[1, :, None] + ring[:, 1]).astype(int)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ref = np.where(ok, m[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)], True).all(1) & m.any()
        differ += int(np.sum(fast != ref))
        total += ref.size
        hidden += int(ref.sum())
    assert hidden > 0.1 * total  # the poses do hide points
    assert differ <= 0.005 * total, (differ, total)


def _sdf_ref(mask, pad=PAD_PX, border=3):
    """Both distance transforms on the whole padded image."""
    import cv2

    m = np.ascontiguousarray(mask, dtype=np.uint8)[border:-border, border:-border]
    m = cv2.copyMakeBorder(m, pad + border, pad + border, pad + border, pad + border, cv2.BORDER_REPLICATE)
    # the fit's own transform (aligned output): OpenCV's rounding follows the output's alignment
    from poseflex_classic.flex.mask import _distance

    inside = _distance(m)
    outside = _distance(1 - m)
    return np.where(m > 0, 0.5 - inside, outside - 0.5).astype(np.float32)


@settings(max_examples=30, deadline=None)
@given(
    q=pose_st,
    holes=st.lists(st.tuples(st.integers(0, W - 1), st.integers(0, H - 1), st.integers(1, 30)), max_size=4),
)
def test_signed_distance_equals_whole_image_transforms(q, holes):
    import cv2

    m = render_mask_coarse(SCENE, q).astype(np.uint8)
    for u, v, r in holes:  # blobs and holes away from the arm's box too
        cv2.circle(m, (u, v), r, int(r % 2), -1)
    # equal up to float32 rounding (OpenCV's rounding also follows the rows' alignment)
    np.testing.assert_allclose(mask_signed_distance(m.astype(bool)), _sdf_ref(m.astype(bool)), rtol=1e-6, atol=1e-5)


@pytest.mark.slow
def test_fit_does_not_depend_on_what_ran_before():
    # the same frame gives the same pose whatever ran before; outside the tests, OpenCV's precise
    # distance transform broke this (its rounding follows its output buffer's alignment, and the
    # choice among basins amplifies 1-ulp differences), hence the aligned buffer in _distance
    import cv2

    from poseflex_classic.estimators import FlexFrame
    from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator
    from poseflex_classic.flex.sim.simulate import simulate_frames

    frames = list(simulate_frames(SCENE, group="G3", n=2, seed=100))
    est = SilhouetteFitEstimator(SCENE, use_skeleton=False)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # as the benchmarks run
    try:
        first = est.estimate(FlexFrame("a", mask=frames[0].mask)).pose.as_array()
        est.estimate(FlexFrame("b", mask=frames[1].mask))
        again = est.estimate(FlexFrame("a", mask=frames[0].mask)).pose.as_array()
    finally:
        cv2.setNumThreads(threads)
    np.testing.assert_array_equal(again, first)
