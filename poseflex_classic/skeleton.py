"""The skeleton estimator: mask -> skeleton -> robust Bezier -> 3D -> PCC angles.

This is the flexible-arm paper's classical baseline (SKL), built without its learned depth
network:

1. **Mask.** The given mask (or, for a colour-only frame,
   :func:`poseflex_classic.segment.segment_arm`) is cleaned to the connected component that
   enters from the image border, holes filled.
2. **Skeleton.** Thinning (``skimage.morphology.skeletonize``) on the mask's bounding box only,
   down-sampled when the box is large; where the mask touches the image border the crop is
   padded by replicating the border, so the skeleton runs straight out of the image instead of
   forking into the image corners. The skeleton pixels become an 8-connected graph; the main
   path runs from the root (where the mask crosses the border, or its widest end) to the pixel
   farthest from it along the graph, which prunes every spur and walks through loops.
3. **Robust Bezier.** A quintic Bezier is fitted to the path by Huber least squares with
   refined chord-length parameters (:mod:`poseflex_classic.bezier`).
4. **Lifting.** A tube of radius ``r`` whose axis point lies at range ``rho`` from the camera
   subtends, from every viewing direction, a half-angle ``a`` with ``sin a = r / rho`` (for a
   straight tube this is exact: the silhouette planes are tangent to the tube and contain a line
   through the camera centre parallel to the axis). So the angle from an axis ray to the
   nearest silhouette ray gives the range, ``rho = r / sin a``, the undistorted form of the
   paper-style ``Z = f r / w``. Angles are measured between unit rays through the undistorted
   camera model; contour pixels on the image border (a truncated silhouette) are left out, and
   so are axis points whose inscribed circle meets the border or which lie on the tip's end
   disc.
5. **Angles.** The PCC model (SPEC section 3; the paper's Eq. 8-10) is first fitted in closed
   form -- bending plane through the known root (yaw and roll), bends from the tangent turning
   over each known segment length -- and then refined by ``scipy.optimize.least_squares`` on
   the lifted points, each residual split into an image-plane part (pixel noise) and a range
   part (the much larger noise of depth from width), plus the observed tip's image position.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from skimage.morphology import skeletonize

from .arm import ArmConfig, PCCPose, canonical_array, wrap_angle
from .bezier import BezierFit, fit_bezier
from .camera import invert_transform, transform_points, undistort_points
from .estimators import FlexEstimator, FlexFrame, FlexResult

__all__ = [
    "SkeletonEstimator",
    "SkeletonPath",
    "clean_mask",
    "fit_pcc_to_points",
    "lift_curve",
    "skeleton_path",
]

_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


# --------------------------------------------------------------------------- mask


def clean_mask(mask) -> tuple[np.ndarray, bool]:
    """The arm's component of a binary mask, holes filled.

    The component chosen is the one with the most pixels on the image border (the arm enters
    from its root side); when none touches the border, the largest.

    Parameters
    ----------
    mask : (H, W) array_like
        Non-zero on the robot.

    Returns
    -------
    mask : (H, W) bool ndarray
        Empty when the input is empty.
    on_border : bool
        Whether the chosen component touches the image border.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    m8 = (m > 0).astype(np.uint8)
    H, W = m8.shape
    bx, by, bw, bh = cv2.boundingRect(m8)  # label only the box around the non-zero pixels
    if bw == 0 or bh == 0:
        return np.zeros(m.shape, bool), False
    n, labels, stats, _ = cv2.connectedComponentsWithStats(
        m8[by : by + bh, bx : bx + bw], connectivity=8
    )
    edges = [labels[:, 0]] if bx == 0 else []
    edges += [labels[:, -1]] if bx + bw == W else []
    edges += [labels[0]] if by == 0 else []
    edges += [labels[-1]] if by + bh == H else []
    counts = np.bincount(np.concatenate(edges), minlength=n) if edges else np.zeros(n, int)
    counts[0] = 0
    if counts.max() > 0:
        k = int(np.argmax(counts))
        on_border = True
    else:
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        on_border = False
    x, y, w, h = stats[k, :4]
    comp = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(comp)
    cv2.drawContours(filled, contours, -1, 1, thickness=-1)
    out = np.zeros(m.shape, bool)
    out[by + y : by + y + h, bx + x : bx + x + w] = filled > 0
    return out, on_border


# --------------------------------------------------------------------------- skeleton


@dataclass(frozen=True, eq=False)
class SkeletonPath:
    """The main path of a mask's skeleton.

    Attributes
    ----------
    uv_px : (K, 2) ndarray
        Path pixels from the root end to the tip, inside the image (u, v).
    root_on_border : bool
        True when the root end is where the mask crosses the image border.
    tip_on_border : bool
        True when the tip end also reaches the border (the tip is out of view).
    scale : int
        Down-sampling factor the thinning ran at.
    n_skeleton : int
        Number of skeleton pixels (all branches).
    """

    uv_px: np.ndarray
    root_on_border: bool
    tip_on_border: bool
    scale: int
    n_skeleton: int


def _pixel_graph(sk: np.ndarray):
    """8-connected graph of skeleton pixels: coordinates (N, 2) rows/cols and a CSR matrix."""
    rr, cc = np.nonzero(sk)
    N = rr.size
    index = -np.ones(sk.shape, np.int64)
    index[rr, cc] = np.arange(N)
    pad = np.pad(index, 1, constant_values=-1)
    rows, cols, wts = [], [], []
    for dr, dc in _NEIGHBOURS:
        nb = pad[rr + 1 + dr, cc + 1 + dc]
        ok = nb >= 0
        rows.append(np.nonzero(ok)[0])
        cols.append(nb[ok])
        wts.append(np.full(int(ok.sum()), np.hypot(dr, dc)))
    g = coo_matrix(
        (np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N)
    )
    return np.column_stack([rr, cc]), g.tocsr()


def skeleton_path(
    mask, *, on_border: bool | None = None, max_pixels: int = 30000
) -> SkeletonPath | None:
    """Main path of the skeleton of a (clean) arm mask, root end first.

    Parameters
    ----------
    mask : (H, W) bool ndarray
        One connected component (see :func:`clean_mask`).
    on_border : bool, optional
        Whether the mask touches the image border (computed when None).
    max_pixels : int
        The bounding box is down-sampled by an integer factor until it holds at most this many
        pixels before thinning (thinning time grows with the box's area).

    Returns
    -------
    SkeletonPath or None
        None for an empty mask or a skeleton of fewer than two pixels.
    """
    m = np.asarray(mask, bool)
    H, W = m.shape
    ys, xs = np.nonzero(m)
    if ys.size == 0:
        return None
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = m[y0:y1, x0:x1].astype(np.uint8)
    touch = {
        "top": y0 == 0 and crop[0].any(),
        "bottom": y1 == H and crop[-1].any(),
        "left": x0 == 0 and crop[:, 0].any(),
        "right": x1 == W and crop[:, -1].any(),
    }
    if on_border is None:
        on_border = any(touch.values())
    # where the mask crosses the border, extend it outward so the skeleton leaves straight
    runs = {
        "top": int(crop[0].sum()) if touch["top"] else 0,
        "bottom": int(crop[-1].sum()) if touch["bottom"] else 0,
        "left": int(crop[:, 0].sum()) if touch["left"] else 0,
        "right": int(crop[:, -1].sum()) if touch["right"] else 0,
    }
    root_side = max(runs, key=runs.get) if on_border and max(runs.values()) > 0 else None
    pads = {k: (v // 2 + 4 if v else 0) for k, v in runs.items()}
    padded = cv2.copyMakeBorder(
        crop, pads["top"], pads["bottom"], pads["left"], pads["right"], cv2.BORDER_REPLICATE
    )
    # one background pixel around everything, so thinning has an outside
    padded = cv2.copyMakeBorder(padded, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    off_r = y0 - pads["top"] - 1
    off_c = x0 - pads["left"] - 1
    scale = 1
    while padded.size / scale**2 > max_pixels:
        scale += 1
    if scale > 1:
        small = cv2.resize(
            padded * 255,
            (max(1, padded.shape[1] // scale), max(1, padded.shape[0] // scale)),
            interpolation=cv2.INTER_AREA,
        )
        small = small >= 128
    else:
        small = padded > 0
    sk = skeletonize(small)
    n_sk = int(sk.sum())
    if n_sk < 2:
        return None
    rc, graph = _pixel_graph(sk)
    # image coordinates of every skeleton pixel (centre of the down-sampled cell)
    v = rc[:, 0] * scale + (scale - 1) / 2.0 + off_r
    u = rc[:, 1] * scale + (scale - 1) / 2.0 + off_c
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    if root_side is not None:
        # the root: the skeleton pixel farthest out on the root side, beyond the border
        key = {"bottom": v, "top": -v, "right": u, "left": -u}[root_side]
        root = int(np.argmax(key))
    else:
        # no border: the end of the longest path with the wider mask around it
        d0 = dijkstra(graph, indices=0)
        a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
        da = dijkstra(graph, indices=a)
        b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
        dt = cv2.distanceTransform(np.pad(m.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]

        dab = dijkstra(graph, indices=[a, b])
        widths = []
        for row in dab:
            near = row <= 10
            vv = np.clip(np.round(v[near]).astype(int), 0, H - 1)
            uu = np.clip(np.round(u[near]).astype(int), 0, W - 1)
            widths.append(float(dt[vv, uu].mean()))
        root = a if widths[0] >= widths[1] else b
    dist, pred = dijkstra(graph, indices=root, return_predecessors=True)
    dist = np.where(np.isfinite(dist), dist, -1.0)
    # tip: the farthest skeleton pixel inside the image
    tip = int(np.argmax(np.where(inside, dist, -1.0)))
    path = [tip]
    while path[-1] != root and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    keep = inside[path]
    uv = np.column_stack([u[path], v[path]])[keep]
    if len(uv) < 2:
        return None
    tu, tv = uv[-1]
    margin = 1.5 * scale
    tip_out = bool(tu <= margin or tv <= margin or tu >= W - 1 - margin or tv >= H - 1 - margin)
    return SkeletonPath(uv, root_side is not None, tip_out, scale, n_sk)


# --------------------------------------------------------------------------- lifting


def _unit_rays(camera, uv_px) -> np.ndarray:
    xy = undistort_points(camera, uv_px)
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def silhouette_contour(mask) -> tuple[np.ndarray, np.ndarray]:
    """Outer contour pixels of a mask and whether each lies on the image border.

    Returns
    -------
    uv_px : (N, 2) ndarray
    on_border : (N,) bool ndarray
    """
    m = np.asarray(mask, bool)
    H, W = m.shape
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), np.zeros(0, bool)
    c = np.concatenate([k.reshape(-1, 2) for k in contours]).astype(float)
    border = (c[:, 0] <= 0) | (c[:, 1] <= 0) | (c[:, 0] >= W - 1) | (c[:, 1] >= H - 1)
    return c, border


def lift_curve(
    camera,
    radius: float,
    curve_uv_px,
    contour_uv_px,
    contour_on_border=None,
    *,
    k: int = 64,
    edge_px: float = 0.5,
):
    """Lift image points of the arm's axis to 3D from the silhouette's local half-width.

    For each curve point the nearest silhouette point on either side of the curve (measured as
    angles between unit rays) gives the two silhouette rays; their bisector is the axis ray
    (this re-centres a skeleton that runs off the axis) and half the angle between them is the
    half-angle ``a``, so ``rho = r / sin a``. Contour pixels are pixel centres half a pixel
    inside the true edge, which is added back.

    Parameters
    ----------
    camera : Camera
    radius : float
        Tube radius (mm).
    curve_uv_px : (M, 2) array_like
        Points on the axis's image (distorted pixels), ordered root to tip.
    contour_uv_px : (N, 2) array_like
        Silhouette contour pixels.
    contour_on_border : (N,) bool array_like, optional
        Contour pixels on the image border; they are not silhouette and are left out.
    k : int
        Nearest contour points searched per curve point.

    Returns
    -------
    points_cam : (M, 3) ndarray
        Axis points in the camera frame (mm), ``rho * ray``.
    half_angle : (M,) ndarray
        Half the angle subtended by the tube at each point (rad).
    valid : (M,) bool ndarray
        False where a side of the silhouette is missing or the inscribed circle meets the image
        border (a truncated width).
    half_width_px : (M,) ndarray
        Half-width in pixels.
    """
    uv = np.asarray(curve_uv_px, dtype=float)
    cu = np.asarray(contour_uv_px, dtype=float)
    border = (
        np.zeros(len(cu), bool)
        if contour_on_border is None
        else np.asarray(contour_on_border, bool)
    )
    real = cu[~border]
    M = len(uv)
    nan3 = np.full((M, 3), np.nan)
    if len(real) < 2 or M < 2:
        return nan3, np.full(M, np.nan), np.zeros(M, bool), np.full(M, np.nan)
    rays = _unit_rays(camera, uv)
    crays = _unit_rays(camera, real)
    tree = cKDTree(crays)
    kk = min(k, len(real))
    chord, idx = tree.query(rays, k=kk)
    chord, idx = chord.reshape(M, kk), idx.reshape(M, kk)
    tang = np.gradient(uv, axis=0)
    rel = real[idx] - uv[:, None, :]
    side = tang[:, None, 0] * rel[..., 1] - tang[:, None, 1] * rel[..., 0]
    big = np.inf
    cl = np.where(side > 0, chord, big)
    cr = np.where(side <= 0, chord, big)
    il, ir = np.argmin(cl, axis=1), np.argmin(cr, axis=1)
    rows = np.arange(M)
    both = np.isfinite(cl[rows, il]) & np.isfinite(cr[rows, ir])
    jl, jr = idx[rows, il], idx[rows, ir]
    ray_l, ray_r = crays[jl], crays[jr]
    mid = ray_l + ray_r
    mid /= np.maximum(np.linalg.norm(mid, axis=1, keepdims=True), 1e-12)
    full = np.arccos(np.clip(np.einsum("ij,ij->i", ray_l, ray_r), -1.0, 1.0))
    w_px = 0.5 * np.linalg.norm(real[jl] - real[jr], axis=1)
    # contour pixel centres sit half a pixel inside the edge on each side
    a = 0.5 * full * (w_px + edge_px) / np.maximum(w_px, 1e-9)
    with np.errstate(divide="ignore"):
        rho = radius / np.sin(np.maximum(a, 1e-9))
    pts = np.where(both[:, None], rho[:, None] * mid, np.nan)
    H, W = camera.shape
    c_uv = 0.5 * (real[jl] + real[jr])
    to_border = np.minimum.reduce([c_uv[:, 0], c_uv[:, 1], W - 1 - c_uv[:, 0], H - 1 - c_uv[:, 1]])
    valid = both & (to_border > 1.15 * w_px + 1.0) & (a > 1e-6)
    return pts, np.where(both, a, np.nan), valid, np.where(both, w_px, np.nan)


# --------------------------------------------------------------------------- PCC fit


def _rotation_inverse(yaw: float, roll: float) -> np.ndarray:
    from .arm import rotation_yaw_roll

    return rotation_yaw_roll(yaw, roll).T


def initial_pose(arm: ArmConfig, points_robot, s_points) -> np.ndarray:
    """Closed-form PCC pose from 3D axis points with known arc lengths.

    The bending plane passes through the root (the robot origin) and contains the yawed root
    tangent ``e = (cos gamma, 0, sin gamma)``; its normal ``m`` is the least-significant
    direction of the points (SVD, no centring). ``e`` is then the unit vector of the x-z plane
    normal to ``m``, which gives the yaw; the roll turns +y onto the in-plane normal toward the
    bend. Bends are the tangent turning over each known segment length.

    Parameters
    ----------
    arm : ArmConfig
    points_robot : (M, 3) array_like
        Axis points, root to tip, robot frame (mm).
    s_points : (M,) array_like
        Their arc lengths from the root (mm).

    Returns
    -------
    q : (n + 2,) ndarray
        Canonical pose array.
    """
    P = np.asarray(points_robot, dtype=float)
    s = np.asarray(s_points, dtype=float)
    n = arm.n_segments
    q = np.zeros(n + 2)
    if len(P) < 3:
        return q
    _, _, Vt = np.linalg.svd(P, full_matrices=False)
    m = Vt[-1]
    e = np.cross(m, [0.0, 1.0, 0.0])
    if np.linalg.norm(e) < 1e-6:
        e = np.array([1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    if e[0] < 0:
        e = -e
    yaw = float(np.clip(np.arctan2(e[2], e[0]), -arm.yaw_limit, arm.yaw_limit))
    nrm = np.cross(m, e)
    if np.mean(P @ nrm) < 0:
        nrm = -nrm
    ey = np.cross(e, [0.0, 1.0, 0.0])
    roll = float(np.arctan2(nrm @ ey, nrm[1]))
    # planar coordinates and headings along the curve
    R = _rotation_inverse(yaw, roll)
    xy = (P @ R.T)[:, :2]
    d = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ends = np.cumsum(arm.part_lengths)
    prev = 0.0
    for j in range(n):
        s_end = ends[j + 1]
        h_end = float(np.interp(s_end, s, heading))
        q[j] = np.clip(h_end - prev, -arm.bend_limit, arm.bend_limit)
        prev = h_end
    q[-2], q[-1] = yaw, roll
    return canonical_array(q)


class _Backbone:
    """Backbone points at fixed arc lengths, fast for the repeated calls of a fit.

    The same chain as :func:`poseflex_classic.arm.arm_frames` (SPEC section 3), with the part
    of each sample precomputed; ``tests/test_skeleton.py`` checks it against ``arm_frames``.
    """

    def __init__(self, arm: ArmConfig, s) -> None:
        self.lengths = arm.part_lengths
        s = np.clip(np.asarray(s, dtype=float), 0.0, arm.length)
        self.part = arm.part_of(s)
        self.u = s - arm.part_starts[self.part]
        self.n = arm.n_segments

    def __call__(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        theta = np.concatenate([[0.0], q[: self.n], [0.0]])
        L = self.lengths
        kappa = np.where(L > 0, theta / np.where(L > 0, L, 1.0), 0.0)
        # base position and heading of every part
        heads = np.concatenate([[0.0], np.cumsum(theta)[:-1]])
        phi_end = theta
        ex = L * np.sinc(phi_end / np.pi)
        ey = L * 0.5 * phi_end * np.sinc(0.5 * phi_end / np.pi) ** 2
        ch, sh = np.cos(heads), np.sin(heads)
        bx = np.concatenate([[0.0], np.cumsum(ch * ex - sh * ey)[:-1]])
        by = np.concatenate([[0.0], np.cumsum(sh * ex + ch * ey)[:-1]])
        p = self.part
        phi = kappa[p] * self.u
        dx = self.u * np.sinc(phi / np.pi)
        dy = self.u * 0.5 * phi * np.sinc(0.5 * phi / np.pi) ** 2
        x = bx[p] + ch[p] * dx - sh[p] * dy
        y = by[p] + sh[p] * dx + ch[p] * dy
        from .arm import rotation_yaw_roll

        R = rotation_yaw_roll(q[-2], q[-1])
        return np.outer(x, R[:, 0]) + np.outer(y, R[:, 1])


def _point_to_polyline(obs_xy, model_xy):
    """Closest point of a polyline to each observation: (index, fraction) of its segment."""
    d2 = (model_xy**2).sum(1)[None, :] - 2.0 * obs_xy @ model_xy.T
    j = np.argmin(d2, axis=1)
    K = len(model_xy)
    best_i = np.zeros(len(obs_xy), int)
    best_f = np.zeros(len(obs_xy))
    best_d = np.full(len(obs_xy), np.inf)
    for lo in (j - 1, j):
        lo = np.clip(lo, 0, K - 2)
        a, b = model_xy[lo], model_xy[lo + 1]
        ab = b - a
        f = np.clip(
            np.einsum("ij,ij->i", obs_xy - a, ab)
            / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18),
            0,
            1,
        )
        p = a + f[:, None] * ab
        dd = ((obs_xy - p) ** 2).sum(-1)
        better = dd < best_d
        best_i = np.where(better, lo, best_i)
        best_f = np.where(better, f, best_f)
        best_d = np.where(better, dd, best_d)
    return best_i, best_f


@dataclass(frozen=True)
class PCCFit:
    """Result of :func:`fit_pcc_to_points`: pose array, its one-sigma, cost, success, reason."""

    q: np.ndarray
    std: np.ndarray
    cost: float
    success: bool
    nfev: int
    reason: str


def fit_pcc_to_points(
    arm: ArmConfig,
    T_cam_robot,
    points_cam,
    q0,
    *,
    sigma_px: float = 1.0,
    f_px: float = 300.0,
    tip_xy=None,
    tip_s: float | None = None,
    sigma_tip_px: float = 2.0,
    range_scale: float = 1.0,
    s_step: float = 0.75,
    max_nfev: int = 30,
) -> PCCFit:
    """Refine a PCC pose against lifted 3D axis points by robust least squares.

    Each observed point ``O`` is matched to the closest point ``P`` of the model's backbone in
    the image (point to polyline, in normalised coordinates). Its residual has an image part,
    ``f (x(P) - x(O)) / sigma_px`` (two components), and a range part, ``(|P| - |O|) / sigma_rho``
    with ``sigma_rho = |O|^2 sigma_px / (f r)``, the error of ``rho = r / sin a`` for an angular
    error of ``sigma_px / f``. The observed tip, where given, pins the model's point at
    ``tip_s`` in the image. A soft-L1 loss keeps wrong widths from dominating.

    Parameters
    ----------
    arm : ArmConfig
    T_cam_robot : (4, 4) array_like
    points_cam : (M, 3) array_like
        Lifted axis points in the camera frame (mm).
    q0 : (n + 2,) array_like
        Starting pose.
    tip_xy : (2,) array_like, optional
        Normalised image coordinates of the observed tip.
    tip_s : float, optional
        Arc length of the model point that ``tip_xy`` observes.

    Returns
    -------
    PCCFit
    """
    T = np.asarray(T_cam_robot, dtype=float)
    O = np.asarray(points_cam, dtype=float)
    o_xy = O[:, :2] / O[:, 2:3]
    o_rho = np.linalg.norm(O, axis=1)
    sig_rho = np.maximum(o_rho**2 * sigma_px / (f_px * arm.radius), 0.05) * range_scale
    s = np.arange(0.0, arm.length + 1e-9, s_step)
    use_tip = tip_xy is not None and tip_s is not None
    s_all = np.append(s, tip_s) if use_tip else s
    R, t = T[:3, :3], T[:3, 3]
    chain = _Backbone(arm, s_all)

    def fun(q):
        Pc = chain(q) @ R.T + t
        z = np.maximum(Pc[:, 2], 1e-3)
        xy = Pc[:, :2] / z[:, None]
        mxy, mrho = xy[: len(s)], np.linalg.norm(Pc[: len(s)], axis=1)
        i, f = _point_to_polyline(o_xy, mxy)
        pxy = mxy[i] + f[:, None] * (mxy[i + 1] - mxy[i])
        prho = mrho[i] + f * (mrho[i + 1] - mrho[i])
        r_img = (pxy - o_xy) * (f_px / sigma_px)
        r_rho = (prho - o_rho) / sig_rho
        parts = [r_img.ravel(), r_rho]
        if use_tip:
            parts.append((xy[-1] - np.asarray(tip_xy)) * (f_px / sigma_tip_px))
        return np.concatenate(parts)

    n = arm.n_segments
    lb = np.concatenate([np.full(n, -arm.bend_limit), [-arm.yaw_limit, -np.inf]])
    ub = np.concatenate([np.full(n, arm.bend_limit), [arm.yaw_limit, np.inf]])
    x0 = np.clip(np.asarray(q0, dtype=float), lb + 1e-6, ub - 1e-6)
    sol = least_squares(
        fun, x0, bounds=(lb, ub), loss="soft_l1", f_scale=3.0, max_nfev=max_nfev, x_scale=0.1
    )
    q = sol.x.copy()
    q[-1] = wrap_angle(q[-1])
    dof = max(sol.fun.size - q.size, 1)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * (2.0 * sol.cost / dof)
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(q.size, np.nan)
    return PCCFit(q, std, float(sol.cost), bool(sol.success), int(sol.nfev), str(sol.message))


# --------------------------------------------------------------------------- estimator


def _arc_length_px(uv):
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])


class SkeletonEstimator(FlexEstimator):
    """The skeleton (SKL) baseline: mask -> skeleton -> robust Bezier -> 3D -> PCC angles.

    Parameters
    ----------
    scene : Scene
    degree : int
        Degree of the Bezier curve (default 5).
    n_samples : int
        Points sampled on the curve for lifting (default 40).
    refine : bool
        Refine the closed-form pose by least squares (default True).
    min_length_px : float
        Shorter skeleton paths fail with status ``too-short`` (default 15).

    Statuses: ``ok``; ``no-input`` (neither mask nor image), ``mask-size``, ``empty-mask``,
    ``too-short`` (skeleton shorter than ``min_length_px``), ``no-depth`` (fewer than four axis
    points with an untruncated width on both sides: typically an arm curled back over itself).

    Notes
    -----
    ``extras`` of an ``ok`` result: ``skeleton_px`` (K, 2) main path, ``curve_px`` (M, 2) the
    fitted Bezier, ``bezier_control_px``, ``bezier_rms_px``, ``points_cam`` and ``points_robot``
    (M, 3) lifted axis points (NaN where not valid), ``valid`` (M,), ``tip_px``,
    ``initial_pose`` (the closed-form pose array), ``fit_cost``, ``fit_nfev``.
    """

    name = "skeleton"

    def __init__(self, scene, **options) -> None:
        super().__init__(scene, **options)
        self.degree = int(options.get("degree", 5))
        self.n_samples = int(options.get("n_samples", 40))
        self.refine = bool(options.get("refine", True))
        self.min_length_px = float(options.get("min_length_px", 15.0))
        self.tip_offset = float(options.get("tip_offset", 1.0))  # in radii, see _tip
        self.tip_model_offset = float(options.get("tip_model_offset", 0.0))  # radii before the end
        self.use_tip = bool(options.get("use_tip", True))
        self.range_scale = float(options.get("range_scale", 1.0))
        self.T_robot_cam = invert_transform(scene.T_cam_robot)

    def _mask_of(self, frame: FlexFrame):
        if frame.mask is not None:
            return np.asarray(frame.mask)
        if frame.image is not None:
            from .segment import segment_arm

            return segment_arm(frame.image)
        return None

    def estimate(self, frame: FlexFrame) -> FlexResult:
        cam, arm = self.scene.camera, self.scene.arm
        raw = self._mask_of(frame)
        if raw is None:
            return FlexResult.failed("no-input")
        if raw.shape != cam.shape:
            return FlexResult.failed("mask-size")
        mask, on_border = clean_mask(raw)
        if not mask.any():
            return FlexResult.failed("empty-mask")
        path = skeleton_path(mask, on_border=on_border)
        if path is None or _arc_length_px(path.uv_px)[-1] < self.min_length_px:
            return FlexResult.failed("too-short")
        uv = path.uv_px
        try:
            step = max(1, len(uv) // 80)
            sub = np.vstack([uv[::step], uv[-1:]]) if (len(uv) - 1) % step else uv[::step]
            bez: BezierFit = fit_bezier(sub, self.degree, f_scale=1.0, n_refine=1)
        except ValueError:
            return FlexResult.failed("too-short")
        curve = bez.sample(self.n_samples)
        contour, cborder = silhouette_contour(mask)
        pts_cam, _, valid, w_px = lift_curve(cam, arm.radius, curve, contour, cborder)
        # the tip: the mask's far end along the curve's end tangent; points near it see the end disc
        tip_px, tip_ok = self._tip(mask, bez)
        L_px = _arc_length_px(curve)
        near_tip = (L_px[-1] - L_px) < 1.5 * np.nan_to_num(w_px) + 2.0
        valid &= ~near_tip
        extras = {
            "skeleton_px": uv,
            "curve_px": curve,
            "bezier_control_px": bez.control,
            "bezier_rms_px": bez.rms,
            "tip_px": tip_px if tip_ok else None,
            "mask_area": int(mask.sum()),
        }
        if valid.sum() < 4:
            # typically the arm curls back over itself and the mask is one blob
            return FlexResult.failed("no-depth", **extras)
        P_cam = pts_cam[valid]
        P_rob = transform_points(self.T_robot_cam, P_cam)
        # arc lengths: 3D distances along the lifted curve, counted back from the tip
        seg = np.linalg.norm(np.diff(P_rob, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        tip_s = arm.length - self.tip_offset * arm.radius
        if tip_ok and not path.tip_on_border:
            # distance from the last valid point to the tip, at that point's depth
            gap = np.linalg.norm(P_cam[-1]) * (np.linalg.norm(tip_px - curve[valid][-1]) / cam.fx)
            s_pts = tip_s - (cum[-1] - cum) - gap
        else:
            s_pts = arm.length - (cum[-1] - cum) - arm.tip_length
        q0 = initial_pose(arm, P_rob, s_pts)
        q = q0
        extras.update(
            points_cam=np.where(valid[:, None], pts_cam, np.nan),
            points_robot=np.where(
                valid[:, None], transform_points(self.T_robot_cam, pts_cam), np.nan
            ),
            valid=valid,
            initial_pose=q0,
        )
        std = None
        cost = float("nan")
        if self.refine:
            tip_xy = None
            if self.use_tip and tip_ok and not path.tip_on_border:
                tip_xy = undistort_points(cam, tip_px[None])[0]
            fit = fit_pcc_to_points(
                arm,
                self.scene.T_cam_robot,
                P_cam,
                q0,
                f_px=cam.fx,
                tip_xy=tip_xy,
                tip_s=arm.length - self.tip_model_offset * arm.radius,
                range_scale=self.range_scale,
            )
            q, std, cost = fit.q, fit.std, fit.cost
            extras.update(fit_cost=fit.cost, fit_nfev=fit.nfev)
        qc = canonical_array(q)
        if std is not None and not np.all(np.isfinite(std)):
            std = None
        return FlexResult(PCCPose.from_array(qc), "ok", cost, std, extras)

    def _tip(self, mask, bez: BezierFit):
        """The mask's far end along the curve's end tangent (distorted px), and whether found."""
        H, W = mask.shape
        end = bez(np.array([1.0]))[0]
        d = bez.tangent(np.array([1.0]))[0]
        nd = np.linalg.norm(d)
        if nd < 1e-9:
            return end, False
        d /= nd
        steps = np.arange(0.0, 200.0, 0.5)
        pts = end[None, :] + steps[:, None] * d[None, :]
        ui, vi = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        on = np.zeros(len(pts), bool)
        on[inside] = mask[vi[inside], ui[inside]]
        if not on[0]:
            return end, True
        k = int(np.argmin(on)) if not on.all() else len(on) - 1
        if not inside[k]:
            return pts[max(k - 1, 0)], False
        return pts[max(k - 1, 0)], True
