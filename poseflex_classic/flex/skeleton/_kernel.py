"""Compiled twins of the skeleton estimator's tube fit (numba).

:func:`tube_residuals` gives the residuals of the numpy reference
:func:`poseflex_classic.flex.skeleton.tube.mask_residuals` (outline generators on the signed
distance, self-occlusion, coverage of mask points) for a batch of poses; :func:`grid_costs`
their Cauchy costs for the coarse grid, abandoning a pose as soon as its partial sum exceeds
the ``n_keep``-th best so far; :func:`lm_fit` the Levenberg-Marquardt loop of
:func:`poseflex_classic.flex.skeleton.tube.fit_pcc_to_mask` around them. Numba needs its own
copies of three pieces of geometry, each tested equal to the one numeric version:
:func:`backbone_points` (the PCC chain of :func:`poseflex_classic.flex.model.arm.arm_frames`),
:func:`project_point` (the distortion of :func:`poseflex_classic.camera.project_points`) and
:func:`bilinear` (``scipy.ndimage.map_coordinates`` of order 1 on clamped positions). The
estimator uses these because a Levenberg-Marquardt iteration on a handful of small arrays is
dominated by numpy's per-call overhead. All are cached (``cache=True``): the first process
compiles them once (about 15-20 s), later ones load them.

The field is the signed distance of :mod:`poseflex_classic.flex.mask` (outside > 0); the
residuals read it negated (inside > 0), as the fit was built.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "backbone_points",
    "bilinear",
    "chain_costs",
    "chain_samples",
    "cover_costs",
    "grid_costs",
    "lm_fit",
    "project_point",
    "render_counts",
    "tube_residuals",
]


@njit(cache=True)
def _sinc(x):
    if abs(x) < 1e-6:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


@njit(cache=True)
def bilinear(field, u, v):
    """``field`` at sub-pixel ``(u, v)``, the position clamped to the field."""
    H, W = field.shape
    u = min(max(u, 0.0), W - 1.000001)
    v = min(max(v, 0.0), H - 1.000001)
    u0, v0 = int(u), int(v)
    fu, fv = u - u0, v - v0
    top = field[v0, u0] * (1 - fu) + field[v0, u0 + 1] * fu
    bot = field[v0 + 1, u0] * (1 - fu) + field[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bot * fv


@njit(cache=True)
def _backbone_into(q, lengths, part, u_s, theta, bx, by, hd, ch_p, sh_p, out):
    """Backbone points (robot frame) of pose ``q`` at the samples ``(part, u_s)`` into ``out``
    ``(M, 3)``; ``theta`` ... ``sh_p`` are work arrays of one entry per part (SPEC section 3)."""
    p = q.shape[0]
    n = p - 2
    NP = lengths.shape[0]
    for j in range(NP):
        theta[j] = q[j - 1] if 1 <= j <= n else 0.0
    # base of every part
    x0 = y0 = h0 = 0.0
    for j in range(NP):
        bx[j], by[j], hd[j] = x0, y0, h0
        L, th = lengths[j], theta[j]
        ex = L * _sinc(th)
        ey = L * 0.5 * th * _sinc(0.5 * th) ** 2
        ch, sh = math.cos(h0), math.sin(h0)
        x0 += ch * ex - sh * ey
        y0 += sh * ex + ch * ey
        h0 += th
    for j in range(NP):
        ch_p[j], sh_p[j] = math.cos(hd[j]), math.sin(hd[j])
    g, d = q[p - 2], q[p - 1]
    cg, sg, cd, sd = math.cos(g), math.sin(g), math.cos(d), math.sin(d)
    # R_e(d) R_y(-g) applied to the planar x and y axes: R_e v = cd v + sd (e x v) + (1 - cd)(e.v) e
    # with e = (cg, 0, sg); R_y(-g) x = e, so R_e e = e; R_y(-g) y = y, e x y = (-sg, 0, cg), e.y = 0
    r0 = (cg, 0.0, sg)
    r1 = (-sd * sg, cd, sd * cg)
    for m in range(part.shape[0]):
        jp = part[m]
        L = lengths[jp]
        kap = theta[jp] / L if L > 0 else 0.0
        uu = u_s[m]
        phi = kap * uu
        dx = uu * _sinc(phi)
        dy = uu * 0.5 * phi * _sinc(0.5 * phi) ** 2
        ch, sh = ch_p[jp], sh_p[jp]
        x = bx[jp] + ch * dx - sh * dy
        y = by[jp] + sh * dx + ch * dy
        out[m, 0] = x * r0[0] + y * r1[0]
        out[m, 1] = x * r0[1] + y * r1[1]
        out[m, 2] = x * r0[2] + y * r1[2]


@njit(cache=True)
def backbone_points(q, lengths, part, u_s):
    """Backbone points ``(M, 3)`` (robot frame, mm) of pose ``q`` ``(n + 2,)`` at arc lengths
    ``part_starts[part] + u_s``; the twin of :func:`poseflex_classic.flex.model.arm.arm_frames`."""
    NP = lengths.shape[0]
    out = np.zeros((part.shape[0], 3))
    w = np.zeros((6, NP))
    _backbone_into(q, lengths, part, u_s, w[0], w[1], w[2], w[3], w[4], w[5], out)
    return out


@njit(cache=True)
def project_point(X, Y, Z, K, k):
    """Pixel ``(u, v)`` of a camera-frame point, depth clamped to 1e-3 mm, OpenCV's model with
    the eight coefficients ``k``; the twin of :func:`poseflex_classic.camera.project_points`."""
    z = max(Z, 1e-3)
    xx, yy = X / z, Y / z
    k1, k2, p1, p2, k3, k4, k5, k6 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7]
    r2 = xx * xx + yy * yy
    rad = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = xx * rad + 2 * p1 * xx * yy + p2 * (r2 + 2 * xx * xx)
    yd = yy * rad + p1 * (r2 + 2 * yy * yy) + 2 * p2 * xx * yy
    return K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]


@njit(cache=True)
def _side(ax, ay, bx, by, px, py):
    """Signed distance of p from the line a->b (positive on the left), 0 for a == b."""
    dx, dy = bx - ax, by - ay
    n = math.sqrt(dx * dx + dy * dy)
    if n < 1e-12:
        return 0.0
    return (dx * (py - ay) - dy * (px - ax)) / n


@njit(cache=True)
def _in_band(uv, m, M, px, py):
    """Whether p lies inside the tube's image between samples m and m + 1, a pixel clear of
    its two silhouette lines (the quadrilateral of their four generator points)."""
    a0, a1 = uv[m, 0], uv[m, 1]  # + side at m
    b0, b1 = uv[m + 1, 0], uv[m + 1, 1]  # + side at m + 1
    c0, c1 = uv[m + 1 + M, 0], uv[m + 1 + M, 1]  # - side at m + 1
    d0, d1 = uv[m + M, 0], uv[m + M, 1]  # - side at m
    s1 = _side(a0, a1, b0, b1, px, py)
    s2 = _side(b0, b1, c0, c1, px, py)
    s3 = _side(c0, c1, d0, d1, px, py)
    s4 = _side(d0, d1, a0, a1, px, py)
    if s1 > 1.0 and s2 >= 0.0 and s3 > 1.0 and s4 >= 0.0:
        return True
    if s1 < -1.0 and s2 <= 0.0 and s3 < -1.0 and s4 <= 0.0:
        return True
    return False


@njit(cache=True)
def tube_residuals(Q, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl):
    """Residuals ``(B, 2M + len(C))`` of poses ``Q`` ``(B, n + 2)``; see the module docstring."""
    return _tube(Q, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl, 0.0, 0)[0]


@njit(cache=True)
def grid_costs(
    Q, loss_c, n_keep, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl
):
    """Cauchy costs ``sum log1p((r / loss_c)^2)`` ``(B,)`` of poses ``Q``, exact for the ``n_keep``
    cheapest; a pose whose partial sum already exceeds the ``n_keep``-th cheapest so far is
    abandoned (``inf``): the terms are non-negative, so it cannot be among them."""
    return _tube(Q, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl, loss_c, n_keep)[1]


@njit(cache=True)
def _tube(Q, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl, loss_c, n_keep):
    """Residuals ``(B, R)`` and, for ``loss_c > 0``, bounded costs ``(B,)`` (see grid_costs)."""
    B = Q.shape[0]
    M = part.shape[0]
    NP = lengths.shape[0]
    KC = C.shape[0]
    out = np.zeros((B, 2 * M + KC))
    theta = np.zeros(NP)
    bx, by, hd = np.zeros(NP), np.zeros(NP), np.zeros(NP)
    Pc = np.zeros((M, 3))
    tan = np.zeros((M, 3))
    uv = np.zeros((2 * M, 2))
    zg = np.zeros(2 * M)
    ok = np.zeros(2 * M, np.bool_)
    cen = np.zeros((M, 2))
    wid = np.zeros(M)
    box = np.zeros((M, 4))  # u min, u max, v min, v max of each band's quadrilateral
    ch_p, sh_p = np.zeros(NP), np.zeros(NP)
    last = np.zeros(KC, np.int64)  # each mask point's nearest sample at the previous pose
    costs = np.zeros(B)
    top = np.full(max(n_keep, 1), np.inf)  # the n_keep cheapest complete costs, ascending
    bounded = loss_c > 0.0
    Pr = np.zeros((M, 3))
    for b in range(B):
        _backbone_into(Q[b], lengths, part, u_s, theta, bx, by, hd, ch_p, sh_p, Pr)
        for m in range(M):
            pr0, pr1, pr2 = Pr[m, 0], Pr[m, 1], Pr[m, 2]
            for i in range(3):
                Pc[m, i] = R[i, 0] * pr0 + R[i, 1] * pr1 + R[i, 2] * pr2 + t[i]
        for m in range(M):
            a = m + 1 if m + 1 < M else m
            c = m - 1 if m > 0 else m
            s = 0.5 if (m > 0 and m + 1 < M) else 1.0
            nn = 0.0
            for i in range(3):
                tan[m, i] = (Pc[a, i] - Pc[c, i]) * s
                nn += tan[m, i] ** 2
            nn = max(math.sqrt(nn), 1e-12)
            for i in range(3):
                tan[m, i] /= nn
        for m in range(M):
            P0, P1, P2 = Pc[m, 0], Pc[m, 1], Pc[m, 2]
            t0, t1, t2 = tan[m, 0], tan[m, 1], tan[m, 2]
            dot = P0 * t0 + P1 * t1 + P2 * t2
            q0, q1, q2 = P0 - dot * t0, P1 - dot * t1, P2 - dot * t2
            bb = max(math.sqrt(q0 * q0 + q1 * q1 + q2 * q2), 1e-9)
            n0 = (t1 * P2 - t2 * P1) / bb
            n1 = (t2 * P0 - t0 * P2) / bb
            n2 = (t0 * P1 - t1 * P0) / bb
            cc = min(radius / bb, 0.99)
            f = radius * cc / bb
            X0, X1, X2 = P0 - f * q0, P1 - f * q1, P2 - f * q2
            sd_ = radius * math.sqrt(1.0 - cc * cc)
            for sgn in range(2):
                sg_ = 1.0 if sgn == 0 else -1.0
                E0, E1, E2 = X0 + sg_ * sd_ * n0, X1 + sg_ * sd_ * n1, X2 + sg_ * sd_ * n2
                u, v = project_point(E0, E1, E2, K, k)
                idx = m + sgn * M
                uv[idx, 0], uv[idx, 1] = u, v
                zg[idx] = P2
                ok[idx] = (
                    (u > 1.0) and (u < W - 2.0) and (v > 1.0) and (v < H - 2.0) and (E2 > 0.5) and (bb > 1.05 * radius)
                )
        for m in range(M):
            cen[m, 0] = 0.5 * (uv[m, 0] + uv[m + M, 0])
            cen[m, 1] = 0.5 * (uv[m, 1] + uv[m + M, 1])
            du, dv = uv[m, 0] - uv[m + M, 0], uv[m, 1] - uv[m + M, 1]
            wid[m] = 0.5 * math.sqrt(du * du + dv * dv)
        if occl:
            for m in range(M - 1):
                # a point inside the band's quadrilateral lies inside these bounds
                i0, i1, i2, i3 = m, m + 1, m + 1 + M, m + M
                box[m, 0] = min(min(uv[i0, 0], uv[i1, 0]), min(uv[i2, 0], uv[i3, 0]))
                box[m, 1] = max(max(uv[i0, 0], uv[i1, 0]), max(uv[i2, 0], uv[i3, 0]))
                box[m, 2] = min(min(uv[i0, 1], uv[i1, 1]), min(uv[i2, 1], uv[i3, 1]))
                box[m, 3] = max(max(uv[i0, 1], uv[i1, 1]), max(uv[i2, 1], uv[i3, 1]))
        zmin = 1e30  # the nearest sample that can hide a generator (none nearer: no test)
        for m in range(1, M):
            zmin = min(zmin, Pc[m, 2])
        acc = 0.0
        for idx in range(2 * M):
            if not ok[idx]:
                continue
            pu, pv = uv[idx, 0], uv[idx, 1]
            gv = -bilinear(field, pu - ou, pv - ov)  # inside > 0
            if occl and gv > 0.0 and zmin < zg[idx] - 2.0 * radius:
                for m in range(M - 1):
                    if (
                        Pc[m + 1, 2] < zg[idx] - 2.0 * radius
                        and box[m, 0] <= pu <= box[m, 1]
                        and box[m, 2] <= pv <= box[m, 3]
                        and _in_band(uv, m, M, pu, pv)
                    ):
                        gv = 0.0
                        break
            out[b, idx] = gv / sig_edge
            if bounded:
                acc += math.log1p((out[b, idx] / loss_c) ** 2)
                if acc > top[n_keep - 1]:
                    break
        if bounded and acc > top[n_keep - 1]:
            costs[b] = np.inf
            continue
        for kk in range(KC):
            # min over samples of (distance - half-width), clipped at 0: stop at the first
            # covering sample, start from last pose's nearest, compare squares before a sqrt
            cu, cv = C[kk, 0], C[kk, 1]
            m0 = last[kk]
            best = 1e30
            for jj in range(M):
                m = m0 + jj
                if m >= M:
                    m -= M
                du, dv = cu - cen[m, 0], cv - cen[m, 1]
                d2 = du * du + dv * dv
                lim = best + wid[m]
                if lim <= 0.0 or d2 >= lim * lim:
                    continue
                best = math.sqrt(d2) - wid[m]
                last[kk] = m
                if best <= 0.0:
                    break
            out[b, 2 * M + kk] = max(best, 0.0) / sig_cover
            if bounded:
                acc += math.log1p((out[b, 2 * M + kk] / loss_c) ** 2)
                if acc > top[n_keep - 1]:
                    break
        if bounded:
            costs[b] = acc if acc <= top[n_keep - 1] else np.inf
            if acc < top[n_keep - 1]:
                j = n_keep - 1
                while j > 0 and top[j - 1] > acc:
                    top[j] = top[j - 1]
                    j -= 1
                top[j] = acc
    return out, costs


@njit(cache=True)
def _robust(r, c):
    s = 0.0
    for i in range(r.shape[0]):
        s += math.log1p((r[i] / c) ** 2)
    return 0.5 * c * c * s


@njit(cache=True)
def _evaluate(X, h, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl):
    """Residuals (S, R) and forward-difference Jacobians (S, R, p) of poses X (S, p)."""
    S, p = X.shape
    Xb = np.empty((S * (p + 1), p))
    for s in range(S):
        for i in range(p + 1):
            for j in range(p):
                Xb[s * (p + 1) + i, j] = X[s, j] + (h if i == j + 1 else 0.0)
    rb = tube_residuals(Xb, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl)
    NR = rb.shape[1]
    r0 = np.empty((S, NR))
    J = np.empty((S, NR, p))
    for s in range(S):
        base = s * (p + 1)
        for q in range(NR):
            r0[s, q] = rb[base, q]
            for j in range(p):
                J[s, q, j] = (rb[base + 1 + j, q] - rb[base, q]) / h
    return r0, J


@njit(cache=True)
def lm_fit(
    X0, lo, hi, stage_c, stage_it, n_multi, h, xtol,
    lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl,
):
    """Levenberg-Marquardt of :func:`poseflex_classic.flex.skeleton.tube.fit_pcc_to_mask`, compiled.

    Same steps as its numpy reference ``tube._lm_numpy``: Cauchy-weighted normal equations with Marquardt
    damping, stages of decreasing loss scale ``stage_c`` with ``stage_it`` iterations each,
    every start iterated until iteration ``n_multi``, then only the cheapest; a start rests for
    the rest of a stage once its step falls below ``xtol`` (or its damping exceeds 1e6), the stage
    ends when every start rests. Returns the
    final poses ``(S, p)``, residuals ``(S, R)``, Jacobians ``(S, R, p)`` and the iteration
    count.
    """
    X = X0.copy()
    S, p = X.shape
    r0, J = _evaluate(X, h, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl)
    NR = r0.shape[1]
    it = 0
    for st in range(stage_c.shape[0]):
        c = stage_c[st]
        S = X.shape[0]
        cost = np.empty(S)
        for s in range(S):
            cost[s] = _robust(r0[s], c)
        lam = np.full(S, 1e-2)
        live = np.ones(S, np.bool_)  # a start whose step fell below xtol (or whose damping blew up) rests
        for _ in range(stage_it[st]):
            it += 1
            if it == n_multi + 1 and S > 1:
                kb = int(np.argmin(cost))
                X, r0, J = X[kb : kb + 1].copy(), r0[kb : kb + 1].copy(), J[kb : kb + 1].copy()
                cost, lam, live = cost[kb : kb + 1].copy(), lam[kb : kb + 1].copy(), live[kb : kb + 1].copy()
                S = 1
            act = np.nonzero(live)[0]
            Xn = np.empty((act.shape[0], p))
            mxs = np.empty(act.shape[0])
            for a in range(act.shape[0]):
                s = act[a]
                Hm = np.zeros((p, p))
                g = np.zeros(p)
                for q in range(NR):
                    rq = r0[s, q]
                    if rq == 0.0:
                        skip = True
                        for j in range(p):
                            if J[s, q, j] != 0.0:
                                skip = False
                                break
                        if skip:
                            continue
                    w = 1.0 / (1.0 + (rq / c) ** 2)
                    for i in range(p):
                        wi = w * J[s, q, i]
                        g[i] += wi * rq
                        for j in range(i, p):
                            Hm[i, j] += wi * J[s, q, j]
                for i in range(p):
                    for j in range(i):
                        Hm[i, j] = Hm[j, i]
                A = Hm.copy()
                for i in range(p):
                    A[i, i] += lam[s] * (Hm[i, i] + 1e-6)
                step = np.linalg.solve(A, -g)
                mx = 0.0
                for j in range(p):
                    Xn[a, j] = min(max(X[s, j] + step[j], lo[j]), hi[j])
                    mx = max(mx, abs(step[j]))
                mxs[a] = mx
            rn, Jn = _evaluate(Xn, h, lengths, part, u_s, R, t, K, k, field, ou, ov, W, H, radius, C, sig_edge, sig_cover, occl)
            for a in range(act.shape[0]):
                s = act[a]
                cn = _robust(rn[a], c)
                if cn < cost[s]:
                    X[s] = Xn[a]
                    r0[s] = rn[a]
                    J[s] = Jn[a]
                    cost[s] = cn
                    lam[s] = max(lam[s] / 5.0, 1e-7)
                else:
                    lam[s] = lam[s] * 8.0
                if mxs[a] < xtol or lam[s] > 1e6:
                    live[s] = False
            if not live.any():
                break
    return X, r0, J, it


@njit(cache=True)
def chain_samples(Q, lengths, part, u_s, R, t, K, k, radius, rmax):
    """Projected backbone samples of poses ``Q`` ``(B, n + 2)`` for the chain search:
    ``(B, M, 3)`` of pixel ``(u, v)`` and the tube's projected half-width there (the mean of the
    image offsets of two radius-long steps normal to the viewing ray); ``u`` is NaN where the
    sample lies behind the camera or beyond the lens' monotonic radius ``rmax``."""
    B = Q.shape[0]
    M = part.shape[0]
    NP = lengths.shape[0]
    out = np.empty((B, M, 3))
    w = np.zeros((6, NP))
    Pr = np.zeros((M, 3))
    for b in range(B):
        _backbone_into(Q[b], lengths, part, u_s, w[0], w[1], w[2], w[3], w[4], w[5], Pr)
        for m in range(M):
            X = R[0, 0] * Pr[m, 0] + R[0, 1] * Pr[m, 1] + R[0, 2] * Pr[m, 2] + t[0]
            Y = R[1, 0] * Pr[m, 0] + R[1, 1] * Pr[m, 1] + R[1, 2] * Pr[m, 2] + t[1]
            Z = R[2, 0] * Pr[m, 0] + R[2, 1] * Pr[m, 1] + R[2, 2] * Pr[m, 2] + t[2]
            if Z < 0.5 or (X * X + Y * Y) > (rmax * Z) ** 2:
                out[b, m, 0] = np.nan
                out[b, m, 1] = np.nan
                out[b, m, 2] = 0.0
                continue
            u, v = project_point(X, Y, Z, K, k)
            # two unit steps normal to the ray: e1 = ray x y-axis, e2 = ray x e1
            nr = math.sqrt(X * X + Y * Y + Z * Z)
            a0, a1, a2 = -Z / nr, 0.0, X / nr
            na = max(math.sqrt(a0 * a0 + a2 * a2), 1e-12)
            a0, a2 = a0 / na, a2 / na
            c0 = (Y * a2 - Z * a1) / nr
            c1 = (Z * a0 - X * a2) / nr
            c2 = (X * a1 - Y * a0) / nr
            u1, v1 = project_point(X + radius * a0, Y + radius * a1, Z + radius * a2, K, k)
            u2, v2 = project_point(X + radius * c0, Y + radius * c1, Z + radius * c2, K, k)
            out[b, m, 0] = u
            out[b, m, 1] = v
            out[b, m, 2] = 0.5 * (math.hypot(u1 - u, v1 - v) + math.hypot(u2 - u, v2 - v))
    return out


@njit(cache=True)
def chain_costs(S, dskel, field, ou, ov, W, H, cap, out_cost, pre_cost, entered):
    """Image-space misfit ``(B,)`` of the chain search's samples ``S`` ``(B, M, 3)``: for each
    sample in the image, its distance to the observed skeleton curve (``dskel``) plus how far
    its depth inside the mask (``-field``) differs from its projected half-width, each capped
    at ``cap`` px; a sample outside the image costs ``pre_cost`` before the chain has entered
    the image (``entered`` ``(B,)``, updated in place) and ``out_cost`` after; one in the image
    but outside the crop of the two images ``2 cap``."""
    B, M = S.shape[0], S.shape[1]
    h, w = field.shape
    out = np.zeros(B)
    for b in range(B):
        acc = 0.0
        for m in range(M):
            u, v = S[b, m, 0], S[b, m, 1]
            if not (u >= 0.0 and u <= W - 1.0 and v >= 0.0 and v <= H - 1.0):
                acc += out_cost if entered[b] else pre_cost
                continue
            entered[b] = True
            x, y = u - ou, v - ov
            if x < 0.0 or y < 0.0 or x > w - 1.0 or y > h - 1.0:
                acc += 2.0 * cap
                continue
            d1 = bilinear(dskel, x, y)
            d2 = abs(-bilinear(field, x, y) - S[b, m, 2])
            acc += min(d1, cap) + min(d2, cap)
        out[b] = acc
    return out


@njit(cache=True)
def cover_costs(S, pts, cap):
    """How well poses cover observed points: ``(B,)`` sums over ``pts`` ``(K, 2)`` of the
    distance to the nearest projected sample of ``S`` ``(B, M, 3)``, capped at ``cap``."""
    B, M = S.shape[0], S.shape[1]
    out = np.zeros(B)
    for b in range(B):
        acc = 0.0
        for kk in range(pts.shape[0]):
            best = cap * cap
            for m in range(M):
                u = S[b, m, 0]
                if u != u:
                    continue
                du, dv = u - pts[kk, 0], S[b, m, 1] - pts[kk, 1]
                d2 = du * du + dv * dv
                if d2 < best:
                    best = d2
            acc += math.sqrt(best)
        out[b] = acc
    return out


@njit(cache=True)
def _hull(px, py, n, hx, hy):
    """Convex hull (Andrew's monotone chain) of the ``n`` points ``(px, py)`` into ``(hx, hy)``
    (counter-clockwise in image coordinates, at most ``n`` vertices); returns the vertex count."""
    order = np.argsort(px[:n] + 1e-9 * py[:n])
    k = 0
    for ii in range(n):  # lower chain
        i = order[ii]
        while k >= 2 and (hx[k - 1] - hx[k - 2]) * (py[i] - hy[k - 2]) - (hy[k - 1] - hy[k - 2]) * (px[i] - hx[k - 2]) <= 0:
            k -= 1
        hx[k], hy[k] = px[i], py[i]
        k += 1
    lo = k + 1
    for ii in range(n - 2, -1, -1):  # upper chain
        i = order[ii]
        while k >= lo and (hx[k - 1] - hx[k - 2]) * (py[i] - hy[k - 2]) - (hy[k - 1] - hy[k - 2]) * (px[i] - hx[k - 2]) <= 0:
            k -= 1
        hx[k], hy[k] = px[i], py[i]
        k += 1
    return max(k - 1, 1)


@njit(cache=True)
def render_counts(q, lengths, part, u_s, R, t, K, k, radius, rmax, n_rim, mask, mask_total):
    """The render check of one pose without an image of it: mask pixels outside the pose's
    render and render pixels off the mask, ``(excess, missing)``.

    The render is that of :func:`poseflex_classic.flex.sim.render.render_mask_coarse`: the
    convex hulls of consecutive disc rims (``n_rim``-gons circumscribed to keep the circle's
    mean radius; discs at the backbone samples ``(part, u_s)``) through the full camera model,
    a pixel set when its centre lies inside a hull; discs behind the camera or beyond the lens'
    monotonic radius ``rmax`` are left out with their pieces. ``mask`` is the observed mask
    (uint8, image size) with ``mask_total`` pixels set.

    Each hull is scanned edge by edge (the rows each edge crosses: two per row of a convex
    hull) and its row spans set at once; the count visits each row's touched columns only.
    """
    H, W = mask.shape
    M = part.shape[0]
    NP = lengths.shape[0]
    w6 = np.zeros((6, NP))
    Pr = np.zeros((M, 3))
    _backbone_into(q, lengths, part, u_s, w6[0], w6[1], w6[2], w6[3], w6[4], w6[5], Pr)
    Pc = np.zeros((M, 3))
    for m in range(M):
        for i in range(3):
            Pc[m, i] = R[i, 0] * Pr[m, 0] + R[i, 1] * Pr[m, 1] + R[i, 2] * Pr[m, 2] + t[i]
    rr = radius / math.sqrt(math.cos(math.pi / n_rim))
    U = np.zeros((M, n_rim))
    V = np.zeros((M, n_rim))
    ok = np.zeros(M, np.bool_)
    umin, umax, vmin, vmax = 1e30, -1e30, 1e30, -1e30
    for m in range(M):
        a = m + 1 if m + 1 < M else m
        c = m - 1 if m > 0 else m
        t0, t1, t2 = Pc[a, 0] - Pc[c, 0], Pc[a, 1] - Pc[c, 1], Pc[a, 2] - Pc[c, 2]
        nt = max(math.sqrt(t0 * t0 + t1 * t1 + t2 * t2), 1e-12)
        t0, t1, t2 = t0 / nt, t1 / nt, t2 / nt
        # an orthonormal pair across the tangent
        if abs(t0) < 0.9:
            e0, e1, e2 = 0.0, -t2, t1  # t x (1, 0, 0)
        else:
            e0, e1, e2 = t2, 0.0, -t0  # t x (0, 1, 0)
        ne = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        e0, e1, e2 = e0 / ne, e1 / ne, e2 / ne
        f0, f1, f2 = t1 * e2 - t2 * e1, t2 * e0 - t0 * e2, t0 * e1 - t1 * e0
        good = True
        for j in range(n_rim):
            ang = 2.0 * math.pi * j / n_rim
            ca, sa = math.cos(ang), math.sin(ang)
            X = Pc[m, 0] + rr * (ca * e0 + sa * f0)
            Y = Pc[m, 1] + rr * (ca * e1 + sa * f1)
            Z = Pc[m, 2] + rr * (ca * e2 + sa * f2)
            if Z <= 0.05 or X * X + Y * Y >= (rmax * Z) ** 2:
                good = False
                break
            u, v = project_point(X, Y, Z, K, k)
            U[m, j], V[m, j] = u, v
        ok[m] = good
        if good:
            for j in range(n_rim):
                umin, umax = min(umin, U[m, j]), max(umax, U[m, j])
                vmin, vmax = min(vmin, V[m, j]), max(vmax, V[m, j])
    x0, x1 = max(0, math.ceil(umin)), min(W - 1, math.floor(umax))
    y0, y1 = max(0, math.ceil(vmin)), min(H - 1, math.floor(vmax))
    if x1 < x0 or y1 < y0:
        return mask_total, 0
    nrow = y1 - y0 + 1
    ncol = x1 - x0 + 1
    canvas = np.zeros((nrow, ncol), np.bool_)
    rlo = np.full(nrow, ncol, np.int64)  # each row's first and last column touched
    rhi = np.full(nrow, -1, np.int64)
    px = np.zeros(2 * n_rim)
    py = np.zeros(2 * n_rim)
    hx = np.zeros(2 * n_rim + 1)
    hy = np.zeros(2 * n_rim + 1)
    xl = np.empty(nrow)
    xr = np.empty(nrow)
    for m in range(M - 1):
        if not (ok[m] and ok[m + 1]):
            continue
        for j in range(n_rim):
            px[j], py[j] = U[m, j], V[m, j]
            px[n_rim + j], py[n_rim + j] = U[m + 1, j], V[m + 1, j]
        nh = _hull(px, py, 2 * n_rim, hx, hy)
        ylo, yhi = 1e30, -1e30
        for i in range(nh):
            ylo, yhi = min(ylo, hy[i]), max(yhi, hy[i])
        ra, rb = max(y0, math.ceil(ylo)), min(y1, math.floor(yhi))
        if rb < ra:
            continue
        for r_ in range(ra - y0, rb - y0 + 1):
            xl[r_], xr[r_] = 1e30, -1e30
        for i in range(nh):
            j2 = i + 1 if i + 1 < nh else 0
            ya, yb = hy[i], hy[j2]
            ea, eb = max(ra, math.ceil(min(ya, yb))), min(rb, math.floor(max(ya, yb)))
            for yy in range(ea, eb + 1):
                if ya == yb:
                    xa, xb = hx[i], hx[j2]
                else:
                    xa = hx[i] + (hx[j2] - hx[i]) * (yy - ya) / (yb - ya)
                    xb = xa
                r_ = yy - y0
                xl[r_], xr[r_] = min(xl[r_], min(xa, xb)), max(xr[r_], max(xa, xb))
        for r_ in range(ra - y0, rb - y0 + 1):
            if xr[r_] < x0 or xl[r_] > x1:
                continue
            ca_, cb_ = max(x0, math.ceil(xl[r_])) - x0, min(x1, math.floor(xr[r_])) - x0
            if cb_ < ca_:
                continue
            canvas[r_, ca_ : cb_ + 1] = True
            rlo[r_] = min(rlo[r_], ca_)
            rhi[r_] = max(rhi[r_], cb_)
    inter = 0
    area = 0
    for r_ in range(nrow):
        row = mask[r_ + y0]
        for xx in range(rlo[r_], rhi[r_] + 1):
            if canvas[r_, xx]:
                area += 1
                if row[xx + x0]:
                    inter += 1
    return mask_total - inter, area - inter
