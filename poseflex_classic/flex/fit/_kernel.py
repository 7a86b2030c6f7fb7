"""Compiled inner loops of the silhouette fit (numba), around the CasADi model's output.

The model side (pixels of the tube's outline points and their Jacobian) is CasADi's compiled C
function (:mod:`poseflex_classic.flex.fit.casadi_model`); what the fit does with that output per
residual evaluation is a few dozen small numpy operations, whose per-call overhead dominated
the fit's time. These kernels do the same arithmetic in one call each:

- :func:`residuals`: the signed-distance residuals, their Jacobian and the active flags
  (bilinear look-up, one-sided hidden points, the centres' half-width term);
- :func:`huber_cost`, :func:`normal_equations` and :func:`damped_step`: the Huber cost, the
  reweighted Gauss-Newton system and the bounded damped step of the Levenberg-Marquardt loop;
- :func:`capsule_cover`: points inside a capsule of another part of the projected tube;
- :func:`hull_cover`: points lying deeper than a margin inside the model's own silhouette, the
  union of the convex hulls of consecutive projected disc rims (the pieces
  :func:`poseflex_classic.flex.sim.render.render_mask_coarse` fills), tested at the same ring of pixel
  centres around each point, without drawing the mask;
- :func:`batch_costs`: the cost of many poses at once for the coarse start grid;
- :func:`table_flags` and :func:`table_costs`: the same cost split in two, the part that depends
  on the pose alone (the cover flags, computed once per scene for the start table) and the
  per-frame look-ups.

``tests/test_silhouette_fit.py`` checks each against the numpy code it replaced. All are cached
(``cache=True``): the first process compiles them (about 10 s), later ones load them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "batch_costs",
    "capsule_cover",
    "damped_step",
    "exact_cover",
    "huber_cost",
    "hull_cover",
    "normal_equations",
    "residuals",
    "scatter",
    "table_costs",
    "table_flags",
]


@njit(cache=True)
def scatter(out, rows, size):
    """Dense vector of length ``size`` from the nonzeros ``out`` at ``rows``."""
    x = np.zeros(size)
    for k in range(rows.size):
        x[rows[k]] = out[k]
    return x


@njit(cache=True)
def _bilinear(img, u, v):
    """Value and gradient of the bilinear interpolant of ``img`` (clipped as the numpy version)."""
    H, W = img.shape
    u = min(max(u, 0.0), W - 1.001)
    v = min(max(v, 0.0), H - 1.001)
    u0 = int(u)  # u >= 0: truncation is the floor
    v0 = int(v)
    a = u - u0
    b = v - v0
    f00 = float(img[v0, u0])
    f01 = float(img[v0, u0 + 1])
    f10 = float(img[v0 + 1, u0])
    f11 = float(img[v0 + 1, u0 + 1])
    val = (1 - b) * ((1 - a) * f00 + a * f01) + b * ((1 - a) * f10 + a * f11)
    du = (1 - b) * (f01 - f00) + b * (f11 - f10)
    dv = (1 - a) * (f10 - f00) + a * (f11 - f01)
    return val, du, dv


@njit(cache=True)
def residuals(x, nq, M, sdf, covered, W, H, pad, r2max, edge_slack=0.0):
    """Residuals (px), Jacobian and active flags of one pose from the model's packed output.

    ``x`` is the dense packed column of :attr:`SilhouetteModel.silhouette` (``uv``, ``J_uv``,
    ``half``, ``J_half``, ``r2``, ``z``), ``covered`` the points hidden by the model's own
    tube. A point beyond the image's edge, like a hidden one, need only lie inside the mask
    (one-sided); a centre's half-width term needs both its edge points seen. Active: in front
    of the camera, inside the distortion's valid radius and within ``pad / 2`` of the image.

    Beyond the image's edge the distance image continues the mask by replication, straight out
    from the edge; an arm leaving the image at an angle runs beside that: a point ``d`` px beyond
    the edge is charged only past ``edge_slack d`` (px) of it.
    """
    P = 3 * M + 1
    o_J = 2 * P
    o_h = o_J + 2 * P * nq
    o_Jh = o_h + M
    o_r2 = o_Jh + M * nq
    o_z = o_r2 + P
    res = np.empty(P)
    J = np.empty((P, nq))
    one = np.empty(P, np.bool_)
    ok = np.empty(P, np.bool_)
    e = 0.5 * pad
    for i in range(P):
        u = x[2 * i]
        v = x[2 * i + 1]
        val, du, dv = _bilinear(sdf, u + pad, v + pad)
        res[i] = val
        for k in range(nq):
            J[i, k] = du * x[o_J + k * 2 * P + 2 * i] + dv * x[o_J + k * 2 * P + 2 * i + 1]
        inside = (u >= 0.0) and (u <= W - 1) and (v >= 0.0) and (v <= H - 1)
        one[i] = covered[i] or not inside
        if not inside and edge_slack > 0.0:
            # how far beyond the edge (the farthest of the four sides), and its direction
            d, su, sv = -u, -1.0, 0.0
            if u - (W - 1) > d:
                d, su, sv = u - (W - 1), 1.0, 0.0
            if -v > d:
                d, su, sv = -v, 0.0, -1.0
            if v - (H - 1) > d:
                d, su, sv = v - (H - 1), 0.0, 1.0
            res[i] -= edge_slack * d
            for k in range(nq):
                J[i, k] -= edge_slack * (su * x[o_J + k * 2 * P + 2 * i] + sv * x[o_J + k * 2 * P + 2 * i + 1])
        near = (u >= -e) and (u <= W - 1 + e) and (v >= -e) and (v <= H - 1 + e)
        ok[i] = (x[o_z + i] > 0.5) and (x[o_r2 + i] < r2max) and near
    act = np.empty(P)
    for i in range(P):
        act[i] = 1.0 if ok[i] else 0.0
    for i in range(M):
        if not (ok[i] and ok[M + i] and ok[2 * M + i]):
            act[i] = 0.0
        one_c = one[i] or one[M + i] or one[2 * M + i]
        one[i] = one_c
        if not one_c:
            res[i] += x[o_h + i]
            for k in range(nq):
                J[i, k] += x[o_Jh + k * M + i]
    for i in range(P):
        if one[i] and res[i] < 0.0:
            res[i] = 0.0
            for k in range(nq):
                J[i, k] = 0.0
    return res, J, act


@njit(cache=True)
def huber_cost(res, act, w, c):
    """Huber cost over the active points plus a fixed charge ``c^2 / 2`` per inactive one."""
    total = 0.0
    for i in range(res.size):
        if act[i] > 0.0:
            a = abs(res[i])
            h = 0.5 * res[i] * res[i] if a <= c else c * (a - 0.5 * c)
            total += w[i] * act[i] * h
        else:
            total += w[i] * (1.0 - act[i]) * 0.5 * c * c
    return total


@njit(cache=True)
def normal_equations(J, res, act, w, c):
    """``J^T W J`` and ``J^T W r`` with the Huber (IRLS) weights ``W``."""
    P, n = J.shape
    A = np.zeros((n, n))
    g = np.zeros(n)
    for i in range(P):
        a = abs(res[i])
        wr = w[i] * act[i] * (1.0 if a <= c else c / max(a, 1e-12))
        if wr == 0.0:
            continue
        for k in range(n):
            jk = J[i, k] * wr
            g[k] += jk * res[i]
            for m in range(k, n):
                A[k, m] += jk * J[i, m]
    for k in range(n):
        for m in range(k):
            A[k, m] = A[m, k]
    return A, g


@njit(cache=True)
def _capsule_hit(pu, pv, cu, cv, half, j, margin):
    au, av = cu[j], cv[j]
    bu, bv = cu[j + 1], cv[j + 1]
    abu, abv = bu - au, bv - av
    L2 = max(abu * abu + abv * abv, 1e-9)
    ru, rv = pu - au, pv - av
    t = min(max((ru * abu + rv * abv) / L2, 0.0), 1.0)
    du, dv = ru - t * abu, rv - t * abv
    rad = max((1 - t) * half[j] + t * half[j + 1] - margin, 0.0)
    return du * du + dv * dv < rad * rad


@njit(cache=True)
def capsule_cover(pu, pv, own, cu, cv, half, margin):
    """Points ``(pu, pv)`` inside a capsule of the tube's centre line ``(cu, cv)`` (radius
    ``half`` less ``margin``), ignoring the capsules next to the point's own sample ``own``
    (segments ``own - 2 .. own + 1``)."""
    Q = pu.size
    M = cu.size
    out = np.zeros(Q, np.bool_)
    for i in range(Q):
        for j in range(M - 1):
            if own[i] - 2 <= j <= own[i] + 1:
                continue
            if _capsule_hit(pu[i], pv[i], cu, cv, half, j, margin):
                out[i] = True
                break
    return out


@njit(cache=True)
def _cross(ou, ov, au, av, bu, bv):
    return (au - ou) * (bv - ov) - (av - ov) * (bu - ou)


@njit(cache=True)
def _hull(pu, pv, order, h):
    """Convex hull (Andrew's monotone chain) of the points, counter-clockwise in image axes.

    ``order`` and ``h`` are scratch arrays (``n`` and ``2 n + 1``); returns the hull's vertex
    count, its indices in ``h[:count]``.
    """
    n = pu.size
    for i in range(n):  # insertion sort by (u, v): n is small
        order[i] = i
        j = i
        while j > 0 and (pu[order[j - 1]] > pu[i] or (pu[order[j - 1]] == pu[i] and pv[order[j - 1]] > pv[i])):
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    k = 0
    for ii in range(n):
        i = order[ii]
        while k >= 2 and _cross(pu[h[k - 2]], pv[h[k - 2]], pu[h[k - 1]], pv[h[k - 1]], pu[i], pv[i]) <= 0:
            k -= 1
        h[k] = i
        k += 1
    lo = k + 1
    for ii in range(n - 2, -1, -1):
        i = order[ii]
        while k >= lo and _cross(pu[h[k - 2]], pv[h[k - 2]], pu[h[k - 1]], pv[h[k - 1]], pu[i], pv[i]) <= 0:
            k -= 1
        h[k] = i
        k += 1
    return k - 1


@njit(cache=True)
def hull_cover(ru, rv, ok, pu, pv, ring_u, ring_v, W, H, tol):
    """Points hidden inside the model's silhouette, tested on a ring of pixel centres.

    ``ru, rv`` (K, n) are the projected disc rims and ``ok`` (K,) their validity; the silhouette
    is the union of the convex hulls of consecutive valid rims. A point is hidden when every
    pixel centre ``rint(p + ring)`` inside the image lies in one of the hulls (grown by ``tol``
    px, for the outline that the polygon filler draws). None is hidden when no piece is valid.
    """
    K, n = ru.shape
    Q = pu.size
    out = np.zeros(Q, np.bool_)
    # the pieces: each hull edge as a unit inward normal and offset, and a bounding box
    nu = np.empty((K, 2 * n))
    nv = np.empty((K, 2 * n))
    off = np.empty((K, 2 * n))
    hn = np.zeros(K, np.int64)
    box = np.empty((K, 4))
    n_piece = 0
    bu = np.empty(2 * n)
    bv = np.empty(2 * n)
    order = np.empty(2 * n, np.int64)
    h = np.empty(4 * n + 1, np.int64)
    for k in range(K - 1):
        if not (ok[k] and ok[k + 1]):
            continue
        for j in range(n):
            bu[j] = ru[k, j]
            bv[j] = rv[k, j]
            bu[n + j] = ru[k + 1, j]
            bv[n + j] = rv[k + 1, j]
        m = _hull(bu, bv, order, h)
        e = 0
        for j in range(m):
            a, b = h[j], h[j + 1 if j + 1 < m else 0]
            eu, ev = bu[b] - bu[a], bv[b] - bv[a]
            L = math.sqrt(eu * eu + ev * ev)
            if L <= 0.0:
                continue
            # signed distance of (u, v) to the edge's line, positive inside: nu u + nv v - off
            nu[n_piece, e] = -ev / L
            nv[n_piece, e] = eu / L
            off[n_piece, e] = (-ev * bu[a] + eu * bv[a]) / L - tol
            e += 1
        hn[n_piece] = e
        box[n_piece, 0] = np.min(bu) - tol
        box[n_piece, 1] = np.max(bu) + tol
        box[n_piece, 2] = np.min(bv) - tol
        box[n_piece, 3] = np.max(bv) + tol
        n_piece += 1
    if n_piece == 0:
        return out
    R = ring_u.size
    reach = 0.0
    for r in range(R):
        reach = max(reach, abs(ring_u[r]), abs(ring_v[r]))
    reach += 0.5
    cand = np.empty(n_piece, np.int64)
    for i in range(Q):
        # the pieces whose box meets the point's ring
        nc = 0
        for p in range(n_piece):
            if pu[i] + reach < box[p, 0] or pu[i] - reach > box[p, 1]:
                continue
            if pv[i] + reach < box[p, 2] or pv[i] - reach > box[p, 3]:
                continue
            cand[nc] = p
            nc += 1
        if nc == 0:
            # no piece near: hidden only when the whole ring is off the image
            hidden = True
            for r in range(R):
                u = np.rint(pu[i] + ring_u[r])
                v = np.rint(pv[i] + ring_v[r])
                if not (u < 0 or u > W - 1 or v < 0 or v > H - 1):
                    hidden = False
                    break
            out[i] = hidden
            continue
        hidden = True
        for r in range(R):
            u = np.rint(pu[i] + ring_u[r])
            v = np.rint(pv[i] + ring_v[r])
            if u < 0 or u > W - 1 or v < 0 or v > H - 1:
                continue  # off the image: does not reveal the point
            hit = False
            for c in range(nc):
                p = cand[c]
                if u < box[p, 0] or u > box[p, 1] or v < box[p, 2] or v > box[p, 3]:
                    continue
                inside = True
                for j in range(hn[p]):
                    if nu[p, j] * u + nv[p, j] * v < off[p, j]:
                        inside = False
                        break
                if inside:
                    hit = True
                    break
            if not hit:
                hidden = False
                break
        out[i] = hidden
    return out


@njit(cache=True)
def batch_costs(uvf, half, sdf, w, c, W, H, pad, margin):
    """Costs of ``B`` poses from the batched model's output (the coarse start grid).

    ``uvf`` (2 P, B) holds the pixels (rows ``u_0, v_0, u_1, ...``), ``half`` (M, B) the
    projected half-widths. The same residuals as :func:`residuals` with the capsule test for
    every hidden point (no Jacobian, no exact cover), and :func:`huber_cost`: the pose-only part
    (:func:`table_flags`) and the look-ups (:func:`table_costs`) in one call.
    """
    add, flags = table_flags(uvf, half, W, H, pad, margin)
    return table_costs(uvf, add, flags, sdf, w, c, pad, 0.0)


@njit(cache=True)
def damped_step(A, g, lam, q, lower, upper):
    """The Levenberg-Marquardt step ``q - (A + lam diag(A) + 1e-9 I)^-1 g``, clipped to bounds.

    Raises ``numpy.linalg.LinAlgError`` when the damped system is singular.
    """
    n = q.size
    B = A.copy()
    for k in range(n):
        B[k, k] += A[k, k] * lam + 1e-9
    dq = np.linalg.solve(B, g)
    out = np.empty(n)
    for k in range(n):
        out[k] = min(max(q[k] - dq[k], lower[k]), upper[k])
    return out


@njit(cache=True)
def exact_cover(x, rims, P, M, nq, own, n_disc, margin, ring_u, ring_v, W, H, tol, near_mm, r2_rims):
    """The covered flags of :meth:`poseflex_classic.flex.fit.solver.SilhouetteSolver.covered` in one call.

    ``x`` is the silhouette model's packed output (``2 P`` pixel coordinates, their Jacobian,
    then the ``M`` half-widths), ``rims`` the rim model's (``u``, ``v``, ``r^2`` and ``z`` of
    ``n_disc`` rims, each a block). The backbone centres are tested against the capsules of the
    other parts (:func:`capsule_cover`), the edge points and the cap against the union of the
    rims' hulls (:func:`hull_cover`).
    """
    u = np.empty(P)
    v = np.empty(P)
    for i in range(P):
        u[i] = x[2 * i]
        v[i] = x[2 * i + 1]
    o = 2 * P + 2 * P * nq
    half = x[o : o + M].copy()
    cu = u[:M].copy()
    cv = v[:M].copy()
    covered = np.zeros(P, np.bool_)
    covered[:M] = capsule_cover(cu, cv, own[:M], cu, cv, half, margin)
    Kn = rims.size // 4
    n = Kn // n_disc
    ru = rims[:Kn].copy().reshape(n_disc, n)
    rv = rims[Kn : 2 * Kn].copy().reshape(n_disc, n)
    ok = np.ones(n_disc, np.bool_)
    for k in range(n_disc):
        for j in range(n):
            idx = k * n + j
            if not (rims[3 * Kn + idx] > near_mm and rims[2 * Kn + idx] < r2_rims):
                ok[k] = False
                break
    covered[M:] = hull_cover(ru, rv, ok, u[M:].copy(), v[M:].copy(), ring_u, ring_v, W, H, tol)
    return covered


@njit(cache=True)
def table_flags(uvf, half, W, H, pad, margin):
    """The pose-only part of :func:`batch_costs` for ``B`` poses (the start table, once per scene).

    Returns ``add`` (P, B), the term added to each point's distance (the centres' half-width
    where they count two-sided, else 0), and ``flags`` (P, B) uint8: bit 0 the point counts
    one-sided (hidden or outside the image), bit 1 it lies within the image's margin.
    """
    P = uvf.shape[0] // 2
    B = uvf.shape[1]
    M = half.shape[0]
    add = np.zeros((P, B))
    flags = np.zeros((P, B), np.uint8)
    cu = np.empty(M)
    cv = np.empty(M)
    hb = np.empty(M)
    one = np.empty(P, np.bool_)
    ins = np.empty(P, np.bool_)
    near = np.empty(P, np.bool_)
    e = 0.5 * pad
    for b in range(B):
        for i in range(M):
            cu[i] = uvf[2 * i, b]
            cv[i] = uvf[2 * i + 1, b]
            hb[i] = half[i, b]
        for i in range(P):
            u = uvf[2 * i, b]
            v = uvf[2 * i + 1, b]
            own = i % M if i < 3 * M else M - 1
            cov = False
            for j in range(M - 1):
                if own - 2 <= j <= own + 1:
                    continue
                if _capsule_hit(u, v, cu, cv, hb, j, margin):
                    cov = True
                    break
            ins[i] = (u >= 0.0) and (u <= W - 1) and (v >= 0.0) and (v <= H - 1)
            one[i] = cov or not ins[i]
            near[i] = (u >= -e) and (u <= W - 1 + e) and (v >= -e) and (v <= H - 1 + e)
        for i in range(M):
            one[i] = one[i] or not ins[M + i] or not ins[2 * M + i]
            near[i] = near[i] and near[M + i] and near[2 * M + i]
            if not one[i]:
                add[i, b] = hb[i]
        for i in range(P):
            flags[i, b] = np.uint8(1 if one[i] else 0) | np.uint8(2 if near[i] else 0)
    return add, flags


@njit(cache=True)
def table_costs(uvf, add, flags, sdf, w, c, pad, far_px):
    """Costs of the table's ``B`` poses on ``sdf``: :func:`batch_costs` from :func:`table_flags`,
    except that a point beyond the image's margin costs as a residual of ``far_px`` (``far_px <=
    c`` gives :func:`batch_costs`' ``c^2 / 2``; more keeps a pose that leaves the view from
    ranking above every pose in it)."""
    P = uvf.shape[0] // 2
    B = uvf.shape[1]
    costs = np.empty(B)
    far = 0.5 * c * c if far_px <= c else c * (far_px - 0.5 * c)
    for b in range(B):
        total = 0.0
        for i in range(P):
            f = flags[i, b]
            if not (f & 2):
                total += w[i] * far
                continue
            r = _bilinear(sdf, uvf[2 * i, b] + pad, uvf[2 * i + 1, b] + pad)[0] + add[i, b]
            if (f & 1) and r < 0.0:
                r = 0.0
            a = abs(r)
            total += w[i] * (0.5 * r * r if a <= c else c * (a - 0.5 * c))
        costs[b] = total
    return costs


@njit(cache=True)
def table_cover_costs(uvf, half, samples, w, c, tol=0.0):
    """The reverse term of the start table's score: how far each of ``samples`` (K, 2) pixels
    of the observed mask lies outside the tube of each of the ``B`` poses.

    For every pose (centres: the first ``M`` points of ``uvf``, half-widths ``half`` (M, B)) and
    sample, ``d`` is the distance to the nearest backbone segment less the half-width there; the
    Huber cost of ``max(d - tol, 0)`` (threshold ``c``), times ``w``, summed over the samples. A pose
    folded inside the mask, whose outline points are cheap, leaves part of the mask uncovered
    and pays here.
    """
    M = half.shape[0]
    B = uvf.shape[1]
    K = samples.shape[0]
    costs = np.empty(B)
    for b in range(B):
        total = 0.0
        for k in range(K):
            pu = samples[k, 0]
            pv = samples[k, 1]
            best = 1e30
            for j in range(M - 1):
                au = uvf[2 * j, b]
                av = uvf[2 * j + 1, b]
                du = uvf[2 * j + 2, b] - au
                dv = uvf[2 * j + 3, b] - av
                L2 = du * du + dv * dv
                t = 0.0
                if L2 > 1e-12:
                    t = ((pu - au) * du + (pv - av) * dv) / L2
                    t = min(max(t, 0.0), 1.0)
                eu = pu - au - t * du
                ev = pv - av - t * dv
                d = math.sqrt(eu * eu + ev * ev) - ((1.0 - t) * half[j, b] + t * half[j + 1, b])
                if d < best:
                    best = d
            best -= tol
            if best > 0.0:
                total += w * (0.5 * best * best if best <= c else c * (best - 0.5 * c))
        costs[b] = total
    return costs
