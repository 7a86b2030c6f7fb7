"""The tube fit: a PCC pose fitted to the mask's outline in pixels, with the known geometry.

Root and root tangent are fixed by the robot frame, every part has its known length, the tube
its known radius. At each backbone sample the two points where the tube's silhouette is
generated (the tangent points of its cross-section seen from the camera) are projected through
the distortion model and must lie on the mask's outline (the signed distance of
:func:`poseflex_classic.flex.mask.mask_signed_distance`, outside > 0, looked up sub-pixel),
unless a nearer part of the tube hides them; every mask outline point, the skeleton curve and
the tip must lie inside the projected tube. Levenberg-Marquardt with a Cauchy loss (wide, then
narrow) from several starts; a coarse grid of poses gives starts where the closed-form one is
not good enough.

The residuals, the grid's bounded costs and the LM loop run compiled
(:mod:`poseflex_classic.flex.skeleton._kernel`); the numpy code here is their reference (the
tests check each against it) and runs where the kernel does not apply (the tip term).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from ...camera import project_points_fast
from ..mask import mask_signed_distance
from ..model.arm import ArmConfig, arm_frames, wrap_angle

__all__ = ["TubeFit", "edge_field", "fit_pcc_to_mask", "grid_poses", "grid_starts", "lookup", "mask_residuals"]


@dataclass(frozen=True, eq=False)
class TubeFit:
    """Result of :func:`fit_pcc_to_mask`.

    Attributes
    ----------
    q : (n + 2,) ndarray
        Fitted pose (roll wrapped, not yet canonical).
    std : (n + 2,) ndarray
        One-sigma of each parameter (rad); inf where no residual depends on it.
    cost : float
        Cauchy cost at ``q``.
    nfev : int
        Levenberg-Marquardt iterations.
    """

    q: np.ndarray
    std: np.ndarray
    cost: float
    nfev: int


def edge_field(mask, margin: int = 8):
    """Signed distance (px, outside > 0) on the mask's bounding box plus ``margin``, and the
    box's top-left pixel ``(u0, v0)`` in the image.

    The 5x5 chamfer distance of :func:`~poseflex_classic.flex.mask.mask_signed_distance`
    (``precise=False``), on the crop padded by one replicated pixel: the image border is not an
    outline.

    Returns
    -------
    field : (h, w) float64 ndarray
    origin_px : (int, int)
    """
    import cv2

    H, W = mask.shape
    bx, by, bw, bh = cv2.boundingRect(np.asarray(mask, bool).view(np.uint8))
    y0, y1 = max(by - margin, 0), min(by + bh + margin, H)
    x0, x1 = max(bx - margin, 0), min(bx + bw + margin, W)
    sdf = mask_signed_distance(mask[y0:y1, x0:x1], pad=1, border=0, precise=False)
    return sdf[1:-1, 1:-1].astype(np.float64), (x0, y0)


def lookup(field, u, v) -> np.ndarray:
    """``field`` at sub-pixel ``(u, v)`` (bilinear, positions clamped to the field).

    >>> f = np.array([[0.0, 1.0], [2.0, 3.0]])
    >>> lookup(f, np.array([0.5, 9.0]), np.array([0.5, 0.0])).round(4).tolist()
    [1.5, 1.0]
    """
    H, W = field.shape
    u = np.clip(u, 0.0, W - 1.000001)
    v = np.clip(v, 0.0, H - 1.000001)
    return map_coordinates(field, [np.ravel(v), np.ravel(u)], order=1, mode="nearest").reshape(np.shape(u))


def project(camera, P) -> np.ndarray:
    """Pixels of camera-frame points ``(..., 3)``, their depth clamped to at least 1e-3 mm."""
    P = np.asarray(P, dtype=float)
    if np.any(P[..., 2] < 1e-3):  # copy only when a point needs clamping
        P = P.copy()
        P[..., 2] = np.maximum(P[..., 2], 1e-3)
    return project_points_fast(camera, P)


def _distortion8(camera) -> np.ndarray:
    k = np.zeros(8)  # the distortion as the compiled kernel takes it
    d = np.asarray(camera.dist, dtype=float).ravel()[:8]
    k[: d.size] = d
    return k


def kernel_geometry(scene) -> tuple:
    """The scene as the compiled kernels take it: ``(part_lengths, R, t, K, dist8, radius,
    r_max)``, ``R, t`` of ``T_cam_robot`` and ``r_max`` just inside the lens's valid radius."""
    arm, cam = scene.arm, scene.camera
    T = np.asarray(scene.T_cam_robot, dtype=float)
    return (
        np.ascontiguousarray(arm.part_lengths, dtype=float),
        np.ascontiguousarray(T[:3, :3]),
        np.ascontiguousarray(T[:3, 3]),
        np.asarray(cam.K, dtype=float),
        _distortion8(cam),
        float(arm.radius),
        0.98 * float(cam.max_valid_radius()),
    )


def mask_residuals(
    arm: ArmConfig,
    T_cam_robot,
    camera,
    field,
    *,
    curve_px=None,
    tip_px=None,
    tip_dir=None,
    origin_px=(0.0, 0.0),
    sigma_edge_px: float = 0.5,
    sigma_curve_px: float = 1.0,
    sigma_tip_px: float = 1.0,
    n_model: int = 37,
    self_occlusion: bool = True,
    compiled: bool = True,
):
    """The residual function of :func:`fit_pcc_to_mask`: poses ``(B, n + 2)`` -> ``(B, R)``.

    ``R = 2 n_model + len(curve_px)`` (+ 1 with the tip term): the outline generators' signed
    distances over ``sigma_edge_px`` (0 where a generator projects outside the image), then how
    far each mask point lies outside the projected tube over ``sigma_curve_px``. ``field`` is
    the outline's signed distance (outside > 0) of a crop whose top-left pixel is
    ``origin_px``. ``compiled`` selects the numba kernel where it applies (no tip term); the
    function then carries ``kernel_args`` for the compiled grid and loop.
    """
    T = np.asarray(T_cam_robot, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    H, W = camera.shape
    ou, ov = float(origin_px[0]), float(origin_px[1])
    s = np.linspace(0.0, arm.length, n_model)
    rr = arm.radius
    use_curve = curve_px is not None and len(curve_px) > 0
    C = np.asarray(curve_px, dtype=float) if use_curve else None
    C2 = (C * C).sum(-1) if use_curve else None
    use_tip = tip_px is not None and tip_dir is not None
    if use_tip:
        tip_px = np.asarray(tip_px, dtype=float)
        tip_dir = np.asarray(tip_dir, dtype=float)
        ang = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
        ca, sa = np.cos(ang), np.sin(ang)

    if compiled and not use_tip:
        from ._kernel import tube_residuals

        part = arm.part_of(s)
        args = (
            np.ascontiguousarray(arm.part_lengths, dtype=float),
            np.ascontiguousarray(part, dtype=np.int64),
            np.ascontiguousarray(s - arm.part_starts[part], dtype=float),
            np.ascontiguousarray(R),
            np.ascontiguousarray(t),
            np.asarray(camera.K, dtype=float),
            _distortion8(camera),
            np.ascontiguousarray(field, dtype=float),
            ou,
            ov,
            float(W),
            float(H),
            float(rr),
            np.ascontiguousarray(C if use_curve else np.zeros((0, 2))),
            float(sigma_edge_px),
            float(sigma_curve_px),
            bool(self_occlusion),
        )

        def fast(Q):
            return tube_residuals(np.ascontiguousarray(np.atleast_2d(Q), dtype=float), *args)

        fast.kernel_args = args  # lets fit_pcc_to_mask run its whole loop compiled
        return fast

    def residuals(Q):
        P = arm_frames(arm, np.atleast_2d(Q), s)[0] @ R.T + t  # (B, M, 3)
        tan = np.gradient(P, axis=1)
        tan /= np.maximum(np.sqrt((tan * tan).sum(-1, keepdims=True)), 1e-12)
        # silhouette generators: tangent points of the cross-section circle seen from the
        # camera centre's projection onto its plane, at distance b from the axis
        perp = P - (P * tan).sum(-1, keepdims=True) * tan
        b = np.maximum(np.sqrt((perp * perp).sum(-1, keepdims=True)), 1e-9)
        tx, ty, tz = tan[..., 0], tan[..., 1], tan[..., 2]
        px, py, pz = P[..., 0], P[..., 1], P[..., 2]
        nrm = np.stack([ty * pz - tz * py, tz * px - tx * pz, tx * py - ty * px], -1) / b
        c = np.minimum(rr / b, 0.99)
        X0 = P - (rr * c / b) * perp
        side = rr * np.sqrt(1.0 - c * c) * nrm
        E = np.concatenate([X0 + side, X0 - side], axis=1)
        uv = project(camera, E)
        u, v = uv[..., 0], uv[..., 1]
        seen = np.tile(b[..., 0] > 1.05 * rr, (1, 2))
        inside = (u > 1.0) & (u < W - 2.0) & (v > 1.0) & (v < H - 2.0) & (E[..., 2] > 0.5) & seen
        g = -lookup(field, u - ou, v - ov)  # inside > 0 from here on
        m = P.shape[1]
        cen = 0.5 * (uv[:, :m] + uv[:, m:])  # projected axis and half-width of each sample
        wid = 0.5 * np.sqrt(((uv[:, :m] - uv[:, m:]) ** 2).sum(-1))
        if self_occlusion:
            # a generator hidden behind a nearer part of the tube need only be inside the mask:
            # hidden means inside the tube's image between two samples (the quadrilateral of
            # their generators, a pixel clear of its silhouette lines) that are nearer to the
            # camera by more than a diameter
            A, Bq = uv[:, None, : m - 1], uv[:, None, 1:m]  # + side at j, j + 1
            Cq, D = uv[:, None, m + 1 :], uv[:, None, m : 2 * m - 1]  # - side at j + 1, j
            pt = uv[:, :, None, :]

            def side(a, b):
                d = b - a
                n_ = np.sqrt((d * d).sum(-1))
                cr = d[..., 0] * (pt[..., 1] - a[..., 1]) - d[..., 1] * (pt[..., 0] - a[..., 0])
                return np.where(n_ > 1e-12, cr / np.maximum(n_, 1e-12), 0.0)

            s1, s2, s3, s4 = side(A, Bq), side(Bq, Cq), side(Cq, D), side(D, A)
            inb = ((s1 > 1) & (s2 >= 0) & (s3 > 1) & (s4 >= 0)) | ((s1 < -1) & (s2 <= 0) & (s3 < -1) & (s4 <= 0))
            zc = np.tile(pz, (1, 2))
            nearer = pz[:, None, 1:] < zc[..., None] - 2.0 * rr
            hidden = np.any(inb & nearer, axis=-1)
            g = np.where(hidden, np.minimum(g, 0.0), g)
        parts = [np.where(inside, g / sigma_edge_px, 0.0)]
        if use_curve:
            # coverage: every observed mask point lies inside the model's projected tube (the
            # union of the samples' discs, dense enough at the default sampling)
            d2 = C2[None, :, None] + (cen * cen).sum(-1)[:, None, :]
            d2 -= 2.0 * np.einsum("kd,bmd->bkm", C, cen)
            gap = np.sqrt(np.maximum(d2, 0.0)) - wid[:, None, :]  # (B, K, M)
            parts.append(np.maximum(gap.min(-1), 0.0) / sigma_curve_px)
        if use_tip:
            Xe, te = P[:, -1], tan[:, -1]  # end disc centre and normal
            a1 = np.cross(te, [1.0, 0.0, 0.0])
            a1 = np.where(np.linalg.norm(a1, axis=-1, keepdims=True) < 1e-6, [0.0, 1.0, 0.0], a1)
            a1 /= np.linalg.norm(a1, axis=-1, keepdims=True)
            a2 = np.cross(te, a1)
            rim = Xe[:, None] + rr * (ca[:, None] * a1[:, None] + sa[:, None] * a2[:, None])
            along = (project(camera, rim) - tip_px) @ tip_dir
            parts.append(along.max(axis=1, keepdims=True) / sigma_tip_px)
        return np.concatenate(parts, axis=1)

    return residuals


def grid_poses(arm: ArmConfig, shape) -> np.ndarray:
    """The coarse grid of :func:`grid_starts`, ``(B, n + 2)``: the centres of ``shape`` equal
    cells of the first bend's ``[0, bend_limit]``, the later bends' ``[-bend_limit, bend_limit]``
    and the yaw's ``[-yaw_limit, yaw_limit]``, then ``shape[3]`` rolls over the circle.

    >>> grid_poses(ArmConfig(segment_lengths=(10.0, 10.0)), (2, 3, 1, 4)).shape
    (24, 4)
    """
    n = arm.n_segments
    na, nb, ng, nd = (int(v) for v in shape)
    bl, yl = arm.bend_limit, arm.yaw_limit

    def centres(a, b, k):
        return a + (b - a) * (np.arange(k) + 0.5) / k

    axes = [centres(0.0, bl, na)]
    axes += [centres(-bl, bl, nb)] * (n - 1)
    axes += [centres(-yl, yl, ng), np.linspace(-np.pi, np.pi, nd, endpoint=False)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n + 2)


def grid_starts(
    arm: ArmConfig,
    T_cam_robot,
    camera,
    field,
    *,
    curve_px=None,
    tip_px=None,
    tip_dir=None,
    origin_px=(0.0, 0.0),
    n_best: int = 3,
    shape=(6, 7, 3, 12),
    n_model: int = 11,
    self_occlusion: bool = True,
    loss_scale: float = 3.0,
    poses=None,
) -> np.ndarray:
    """The ``n_best`` poses of a coarse grid with the lowest outline-and-tip cost.

    ``poses`` ``(B, n + 2)``, when given, are scored instead of the grid (a caller's subset of
    :func:`grid_poses`).

    The grid spans the arm's joint limits (SPEC section 5): the first bend over
    ``[0, bend_limit]`` (the canonical flip), later ones over ``[-bend_limit, bend_limit]``,
    the yaw over ``[-yaw_limit, yaw_limit]`` (the centres of ``shape`` equal cells of each
    range) and the full roll; each pose is scored by the Cauchy cost of :func:`mask_residuals` on a coarse backbone
    (``n_model`` samples), all in one batched evaluation.

    Returns
    -------
    (n_best, n + 2) ndarray
    """
    Q = grid_poses(arm, shape) if poses is None else np.asarray(poses, dtype=float)
    if len(Q) == 0:
        return Q
    res = mask_residuals(
        arm,
        T_cam_robot,
        camera,
        field,
        curve_px=curve_px,
        tip_px=tip_px,
        tip_dir=tip_dir,
        origin_px=origin_px,
        n_model=n_model,
        self_occlusion=self_occlusion,
    )
    kernel_args = getattr(res, "kernel_args", None)
    if kernel_args is not None:
        # compiled, and a pose is dropped as soon as it cannot be among the n_best
        from ._kernel import grid_costs

        cost = grid_costs(Q, float(loss_scale), int(n_best), *kernel_args)
    else:
        cost = np.empty(len(Q))
        for i in range(0, len(Q), 512):
            r = res(Q[i : i + 512])
            cost[i : i + 512] = np.log1p((r / loss_scale) ** 2).sum(-1)
    return Q[np.argsort(cost, kind="stable")[:n_best]]


def _lm_numpy(evaluate, X, lo, hi, stages, n_multi, xtol):
    """The reference Levenberg-Marquardt loop (the compiled ``_kernel.lm_fit`` is its twin).

    Cauchy-weighted normal equations with Marquardt damping; stages ``[(loss scale,
    iterations), ...]``; every start iterated until iteration ``n_multi``, then only the
    cheapest; a start rests for the rest of a stage once its step falls below ``xtol`` (or its
    damping exceeds 1e6). Returns poses, residuals, Jacobians and the iteration count.
    """
    p = X.shape[1]
    r0, J = evaluate(X)
    it = 0
    for c, n_it in stages:
        cost = 0.5 * c**2 * np.log1p((r0 / c) ** 2).sum(-1)
        lam = np.full(len(X), 1e-2)
        live = np.ones(len(X), bool)  # a start whose step fell below xtol (or damping blew up) rests
        for _ in range(n_it):
            it += 1
            if it == n_multi + 1 and len(X) > 1:  # keep only the best start from here on
                k = int(np.argmin(cost))
                X, r0, J, cost, lam, live = X[[k]], r0[[k]], J[[k]], cost[[k]], lam[[k]], live[[k]]
            a = np.nonzero(live)[0]
            w = 1.0 / (1.0 + (r0[a] / c) ** 2)
            JW = np.swapaxes(J[a], 1, 2) * w[:, None, :]
            Hm = JW @ J[a]
            g = (JW @ r0[a][..., None])[..., 0]
            diag = np.einsum("sii->si", Hm)
            damp = lam[a][:, None, None] * (diag[:, :, None] * np.eye(p) + 1e-6 * np.eye(p))
            step = np.linalg.solve(Hm + damp, -g[..., None])[..., 0]
            Xn = np.clip(X[a] + step, lo, hi)
            rn, Jn = evaluate(Xn)
            cn = 0.5 * c**2 * np.log1p((rn / c) ** 2).sum(-1)
            ok = cn < cost[a]
            X[a] = np.where(ok[:, None], Xn, X[a])
            r0[a] = np.where(ok[:, None], rn, r0[a])
            J[a] = np.where(ok[:, None, None], Jn, J[a])
            cost[a] = np.where(ok, cn, cost[a])
            lam[a] = np.where(ok, np.maximum(lam[a] / 5.0, 1e-7), lam[a] * 8.0)
            live[a] = ~((np.abs(step).max(-1) < xtol) | (lam[a] > 1e6))
            if not live.any():
                break
    return X, r0, J, it


def fit_pcc_to_mask(
    arm: ArmConfig,
    T_cam_robot,
    camera,
    field,
    q0,
    *,
    curve_px=None,
    tip_px=None,
    tip_dir=None,
    origin_px=(0.0, 0.0),
    sigma_edge_px: float = 0.5,
    sigma_curve_px: float = 1.0,
    sigma_tip_px: float = 1.0,
    n_model: int = 37,
    max_iter: int = 12,
    n_multi: int = 4,
    xtol: float = 1e-5,
    loss_scale: float = 3.0,
    coarse_scale: float = 4.0,
    coarse_iter: int = 6,
    self_occlusion: bool = True,
    compiled: bool = True,
    choose=None,
) -> TubeFit:
    """Fit the PCC pose to the mask's outline, the skeleton curve and the tip, in pixels.

    The model is the tube itself: at each of ``n_model`` backbone samples ``X`` (camera frame,
    root and root tangent fixed by the robot frame, every part at its known length) the two
    points ``X +- r n`` with ``n`` normal to both the backbone tangent and the viewing ray are
    where the tube's silhouette is generated (exact for a straight tube). They are projected
    through the full distortion model and each should lie on the mask's edge: its residual is
    the signed edge distance there (sub-pixel) over ``sigma_edge_px``. Samples that project
    outside the image (or within a pixel of its border) give no residual. The mask points
    ``curve_px`` (skeleton curve and outline) must lie inside the projected tube; the observed
    tip, the mask's far end along ``tip_dir``, is matched by the model's end disc's farthest
    rim point along the same direction. A Cauchy loss of scale ``loss_scale`` (in sigmas)
    handles edges hidden by the arm itself or cut by occluders.

    Levenberg-Marquardt with a forward-difference Jacobian: the ``n + 3`` poses of one
    Jacobian are one batched evaluation. Several starting poses may be given (``(S, n + 2)``);
    the lowest final cost wins, or the one ``choose(X (S, n + 2), cost (S,)) -> index`` picks
    (from the starts still iterated after ``n_multi`` iterations). A wide loss (``coarse_scale`` times ``loss_scale``) comes first
    for ``coarse_iter`` iterations: the outline cost of a far pose saturates at the narrow one
    and gives no gradient.

    Parameters
    ----------
    arm : ArmConfig
    T_cam_robot : (4, 4) array_like
    camera : Camera
    field : (h, w) ndarray
        Signed distance to the mask's outline (outside > 0, :func:`edge_field`), possibly of a
        crop whose top-left pixel is ``origin_px`` in the image.
    q0 : (n + 2,) or (S, n + 2) array_like
    curve_px : (K, 2) array_like, optional
        Mask points the tube must cover (image pixels).
    tip_px, tip_dir : (2,) array_like, optional
        Observed tip (image pixels) and the unit direction it was searched along.

    Returns
    -------
    TubeFit
    """
    n = arm.n_segments
    residuals = mask_residuals(
        arm,
        T_cam_robot,
        camera,
        field,
        curve_px=curve_px,
        tip_px=tip_px,
        tip_dir=tip_dir,
        origin_px=origin_px,
        sigma_edge_px=sigma_edge_px,
        sigma_curve_px=sigma_curve_px,
        sigma_tip_px=sigma_tip_px,
        n_model=n_model,
        self_occlusion=self_occlusion,
        compiled=compiled,
    )
    lo = np.concatenate([np.full(n, -arm.bend_limit), [-arm.yaw_limit, -np.inf]])
    hi = -lo
    p = n + 2
    h = 1e-5
    X = np.clip(np.atleast_2d(np.asarray(q0, dtype=float)), lo, hi)
    stages = [(coarse_scale * loss_scale, coarse_iter)] if coarse_scale > 0 else []
    stages.append((loss_scale, max_iter))
    kernel_args = getattr(residuals, "kernel_args", None) if compiled else None
    if kernel_args is not None:
        from ._kernel import lm_fit

        X, r0, J, it = lm_fit(
            np.ascontiguousarray(X),
            lo,
            hi,
            np.array([c for c, _ in stages], dtype=float),
            np.array([n_it for _, n_it in stages], dtype=np.int64),
            int(n_multi),
            h,
            float(xtol),
            *kernel_args,
        )
    else:
        offsets = np.vstack([np.zeros(p), np.eye(p) * h])  # each pose and its p perturbations

        def evaluate(X):
            """Residuals (S, R) and Jacobians (S, R, p) of poses X (S, p)."""
            rb = residuals((X[:, None, :] + offsets[None]).reshape(-1, p)).reshape(len(X), p + 1, -1)
            r0 = rb[:, 0]
            return r0, np.swapaxes(rb[:, 1:] - r0[:, None], 1, 2) / h

        X, r0, J, it = _lm_numpy(evaluate, X, lo, hi, stages, n_multi, xtol)
    cost = 0.5 * loss_scale**2 * np.log1p((r0 / loss_scale) ** 2).sum(-1)
    k = int(np.argmin(cost)) if choose is None or len(X) == 1 else int(choose(X, cost))
    x, r0, J, w, cost = X[k], r0[k], J[k], 1.0 / (1.0 + (r0[k] / loss_scale) ** 2), float(cost[k])
    q = x.copy()
    q[-1] = wrap_angle(q[-1])
    dof = max(int(np.count_nonzero(r0)) - q.size, 1)
    # a parameter no residual depends on (the roll of a straight arm, a bend whose segment is
    # hidden) has an infinite one-sigma; the others come from the rest of the normal matrix
    std = np.full(q.size, np.inf)
    Hn = (J.T * w) @ J
    live = np.diag(Hn) > 1e-9 * max(float(np.max(np.diag(Hn))), 1e-300)
    try:
        cov = np.linalg.inv(Hn[np.ix_(live, live)]) * (2.0 * cost / dof)
        std[live] = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        pass
    return TubeFit(q, std, cost, int(it))
