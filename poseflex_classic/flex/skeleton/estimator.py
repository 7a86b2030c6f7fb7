"""The skeleton estimator: mask -> skeleton -> robust Bezier -> 3D -> PCC angles.

This is the flexible-arm paper's classical baseline (SKL), built without its learned depth
network:

1. **Mask.** The given mask (or, for a colour-only frame,
   :func:`poseflex_classic.flex.segment.segment_arm`) is cleaned to the connected component that
   enters from the image border, holes filled.
2. **Skeleton.** Thinning (``skimage.morphology.skeletonize``) on the mask's bounding box only,
   down-sampled when the box is large; where the mask touches the image border the crop is
   padded by replicating the border, so the skeleton runs straight out of the image instead of
   forking into the image corners. The skeleton pixels become an 8-connected graph; the main
   path runs from the root (where the mask crosses the border, or its widest end) to the pixel
   farthest from it along the graph, which prunes every spur and walks through loops.
3. **Robust Bezier.** A quintic Bezier is fitted to the path by Huber least squares with
   refined chord-length parameters (:mod:`poseflex_classic.flex.skeleton.bezier`).
4. **Lifting** (a starting pose only). A tube of radius ``r`` whose axis point lies at range
   ``rho`` subtends a half-angle ``a`` with ``sin a = r / rho``; the angle from an axis ray to
   the nearest silhouette ray gives ``rho`` (the undistorted form of the paper-style
   ``Z = f r / w``), and a closed-form PCC pose follows (bending plane through the known root,
   bends from the tangent turning over each known segment length). Its range is biased by
   several per cent, so it only seeds the fit below.
5. **Tube fit.** The PCC pose is fitted to the 2D evidence directly, with the known geometry:
   root and root tangent fixed by the robot frame, every part at its known length, the tube's
   radius known. At each backbone sample the two points where the tube's silhouette is
   generated (the tangent points of its cross-section seen from the camera) are projected
   through the distortion model and must lie on the mask's edge (a sub-pixel signed edge
   distance), unless a nearer part of the tube hides them; every mask outline point, the
   skeleton curve and the tip must lie inside the projected tube. Levenberg-Marquardt with a
   Cauchy loss (wide, then narrow) from the closed-form pose (alone first: where that fit is
   already at the noise level the grid is skipped), a coarse grid, and restarts of the weakly
   observed distal bend; the residuals, the grid's costs (a pose is dropped once it cannot be
   among the best) and the LM loop are compiled with numba
   (:mod:`poseflex_classic.flex.skeleton._kernel`, with numpy references here). Frames where the
   mask is one blob (the arm curled toward the camera) are fitted the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from skimage.morphology import skeletonize

from ...camera import invert_transform, project_points_fast, transform_points, undistort_points
from ..base import FlexEstimator, FlexFrame, FlexResult
from ..model.arm import ArmConfig, PCCPose, canonical_array, rotation_yaw_roll, wrap_angle
from .bezier import BezierFit, fit_bezier

__all__ = [
    "SkeletonEstimator",
    "SkeletonPath",
    "clean_mask",
    "fit_pcc_to_mask",
    "fit_pcc_to_points",
    "grid_starts",
    "lift_curve",
    "signed_edge_distance",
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
    bx, by, bw, bh = cv2.boundingRect(m.view(np.uint8))
    if bw == 0 or bh == 0:
        return None
    y0, y1, x0, x1 = by, by + bh, bx, bx + bw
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
    from ..model.arm import rotation_yaw_roll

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

    The same chain as :func:`poseflex_classic.flex.model.arm.arm_frames` (SPEC section 3), with the part
    of each sample precomputed; ``tests/test_skeleton.py`` checks it against ``arm_frames``.
    """

    def __init__(self, arm: ArmConfig, s) -> None:
        self.lengths = arm.part_lengths
        s = np.clip(np.asarray(s, dtype=float), 0.0, arm.length)
        self.part = arm.part_of(s)
        self.u = s - arm.part_starts[self.part]
        self.n = arm.n_segments

    def __call__(self, q) -> np.ndarray:
        """Backbone points ``(M, 3)`` for a pose ``(n + 2,)``, or ``(B, M, 3)`` for ``(B, n + 2)``."""
        q = np.asarray(q, dtype=float)
        Q = np.atleast_2d(q)
        B, n = len(Q), self.n
        theta = np.zeros((B, n + 2))
        theta[:, 1 : n + 1] = Q[:, :n]
        L = self.lengths
        kappa = theta * np.where(L > 0, 1.0 / np.where(L > 0, L, 1.0), 0.0)
        # base position and heading of every part
        heads = np.concatenate([np.zeros((B, 1)), np.cumsum(theta, axis=1)[:, :-1]], axis=1)
        ex = L * np.sinc(theta / np.pi)
        ey = L * 0.5 * theta * np.sinc(0.5 * theta / np.pi) ** 2
        ch, sh = np.cos(heads), np.sin(heads)
        zero = np.zeros((B, 1))
        bx = np.concatenate([zero, np.cumsum(ch * ex - sh * ey, axis=1)[:, :-1]], axis=1)
        by = np.concatenate([zero, np.cumsum(sh * ex + ch * ey, axis=1)[:, :-1]], axis=1)
        p, u = self.part, self.u
        phi = kappa[:, p] * u
        dx = u * np.sinc(phi / np.pi)
        dy = u * 0.5 * phi * np.sinc(0.5 * phi / np.pi) ** 2
        x = bx[:, p] + ch[:, p] * dx - sh[:, p] * dy
        y = by[:, p] + sh[:, p] * dx + ch[:, p] * dy
        R = rotation_yaw_roll(Q[:, -2], Q[:, -1])
        P = x[..., None] * R[:, None, :, 0] + y[..., None] * R[:, None, :, 1]
        return P[0] if q.ndim == 1 else P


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


def signed_edge_distance(mask) -> np.ndarray:
    """Signed distance (px) to the mask's boundary: positive inside, zero on the edge.

    The edge lies halfway between a boundary pixel's centre and its outside neighbour's, so
    bilinear interpolation of this field puts the zero crossing at the pixel edge (sub-pixel).
    Pixels outside the image count as neither inside nor outside (the border is not an edge).
    """
    m = np.asarray(mask, np.uint8)
    pad = cv2.copyMakeBorder(m, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    din = cv2.distanceTransform(pad, cv2.DIST_L2, 5)[1:-1, 1:-1]
    dout = cv2.distanceTransform(1 - pad, cv2.DIST_L2, 5)[1:-1, 1:-1]
    return np.where(m > 0, din - 0.5, 0.5 - dout).astype(np.float64)


def _bilinear(field, u, v):
    """``field`` at sub-pixel ``(u, v)`` (clamped to the field); same shape as ``u``."""
    H, W = field.shape
    u = np.clip(u, 0.0, W - 1.000001)
    v = np.clip(v, 0.0, H - 1.000001)
    u0, v0 = u.astype(np.int64), v.astype(np.int64)
    fu, fv = u - u0, v - v0
    f00 = field[v0, u0]
    f01 = field[v0, u0 + 1]
    f10 = field[v0 + 1, u0]
    f11 = field[v0 + 1, u0 + 1]
    return (f00 * (1 - fu) + f01 * fu) * (1 - fv) + (f10 * (1 - fu) + f11 * fu) * fv


class _Projector:
    """Batched pinhole + OpenCV distortion to pixels, points ``(..., 3)`` clamped to z >= 1e-3 mm."""

    def __init__(self, camera) -> None:
        self.camera = camera
        k = np.zeros(8)  # the distortion and camera matrix as the compiled kernel takes them
        d = np.asarray(camera.dist, dtype=float).ravel()[:8]
        k[: d.size] = d
        self.k = k
        self.K = np.asarray(camera.K, dtype=float)

    def __call__(self, P) -> np.ndarray:
        P = np.asarray(P, dtype=float)
        if np.any(P[..., 2] < 1e-3):  # copy only when a point needs clamping
            P = P.copy()
            P[..., 2] = np.maximum(P[..., 2], 1e-3)
        return project_points_fast(self.camera, P)


def _mask_residuals(
    arm,
    T_cam_robot,
    camera,
    edge_field,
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

    ``compiled`` selects the numba kernel (:mod:`poseflex_classic.flex.skeleton._kernel`) where it
    applies (no tip term); the numpy code below is its reference.
    """
    T = np.asarray(T_cam_robot, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    proj = _Projector(camera)
    H, W = camera.shape
    ou, ov = float(origin_px[0]), float(origin_px[1])
    s = np.linspace(0.0, arm.length, n_model)
    chain = _Backbone(arm, s)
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

        args = (
            np.ascontiguousarray(chain.lengths, dtype=float),
            np.ascontiguousarray(chain.part, dtype=np.int64),
            np.ascontiguousarray(chain.u, dtype=float),
            np.ascontiguousarray(R),
            np.ascontiguousarray(t),
            proj.K,
            proj.k,
            np.ascontiguousarray(edge_field, dtype=float),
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
        P = chain(Q) @ R.T + t  # (B, M, 3)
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
        uv = proj(E)
        u, v = uv[..., 0], uv[..., 1]
        seen = np.tile(b[..., 0] > 1.05 * rr, (1, 2))
        inside = (u > 1.0) & (u < W - 2.0) & (v > 1.0) & (v < H - 2.0) & (E[..., 2] > 0.5) & seen
        g = _bilinear(edge_field, u - ou, v - ov)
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
            inb = ((s1 > 1) & (s2 >= 0) & (s3 > 1) & (s4 >= 0)) | (
                (s1 < -1) & (s2 <= 0) & (s3 < -1) & (s4 <= 0)
            )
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
            along = (proj(rim) - tip_px) @ tip_dir
            parts.append(along.max(axis=1, keepdims=True) / sigma_tip_px)
        return np.concatenate(parts, axis=1)

    return residuals


def grid_starts(
    arm: ArmConfig,
    T_cam_robot,
    camera,
    edge_field,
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
) -> np.ndarray:
    """The ``n_best`` poses of a coarse grid with the lowest outline-and-tip cost.

    The grid spans the bends (the first bend over ``[0.05, 1.3]`` after the canonical flip,
    later ones over ``[-1.2, 1.2]`` rad), the yaw over ``[-0.25, 0.25]`` and the full roll;
    each pose is scored by the robust cost of :func:`fit_pcc_to_mask`'s outline and tip terms
    on a coarse backbone (13 samples), all in one batched evaluation.

    Returns
    -------
    (n_best, n + 2) ndarray
    """
    n = arm.n_segments
    na, nb, ng, nd = shape
    axes = [np.linspace(0.05, 1.3, na)]
    axes += [np.linspace(-1.2, 1.2, nb)] * (n - 1)
    axes += [np.linspace(-0.25, 0.25, ng), np.linspace(-np.pi, np.pi, nd, endpoint=False)]
    Q = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n + 2)
    res = _mask_residuals(
        arm,
        T_cam_robot,
        camera,
        edge_field,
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


def fit_pcc_to_mask(
    arm: ArmConfig,
    T_cam_robot,
    camera,
    edge_field,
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
) -> PCCFit:
    """Fit the PCC pose to the mask's outline, the skeleton curve and the tip, in pixels.

    The model is the tube itself: at each of ``n_model`` backbone samples ``X`` (camera frame,
    root and root tangent fixed by the robot frame, every part at its known length) the two
    points ``X +- r n`` with ``n`` normal to both the backbone tangent and the viewing ray are
    where the tube's silhouette is generated (exact for a straight tube). They are projected
    through the full distortion model and each should lie on the mask's edge: its residual is
    the signed edge distance there (:func:`signed_edge_distance`, sub-pixel) over
    ``sigma_edge_px``. Samples that project outside the image (or within a pixel of its border)
    give no residual. The skeleton curve, where given, adds a weak point-to-polyline term (the
    skeleton of a foreshortened tube runs off the projected axis by several pixels, hence the
    large ``sigma_curve_px``); the observed tip, the mask's far end along ``tip_dir``, is matched
    by the model's end disc's farthest rim point along the same direction. A Cauchy loss of
    scale ``loss_scale`` (in sigmas) handles edges hidden by the arm itself or cut by occluders.

    Levenberg-Marquardt with a forward-difference Jacobian: the ``n + 3`` poses of one
    Jacobian are one batched evaluation. Several starting poses may be given (``(S, n + 2)``);
    the lowest final cost wins.

    Parameters
    ----------
    arm : ArmConfig
    T_cam_robot : (4, 4) array_like
    camera : Camera
    edge_field : (h, w) ndarray
        Signed edge distance of the mask, possibly of a crop whose top-left pixel is
        ``origin_px`` in the image.
    q0 : (n + 2,) or (S, n + 2) array_like
    curve_px : (K, 2) array_like, optional
        Skeleton curve (image pixels).
    tip_px, tip_dir : (2,) array_like, optional
        Observed tip (image pixels) and the unit direction it was searched along.

    Returns
    -------
    PCCFit
    """
    n = arm.n_segments
    residuals = _mask_residuals(
        arm,
        T_cam_robot,
        camera,
        edge_field,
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

    def robust(r, c=loss_scale):
        return 0.5 * c**2 * np.log1p((r / c) ** 2).sum(-1)

    p = n + 2
    h = 1e-5
    offsets = np.vstack([np.zeros(p), np.eye(p) * h])  # each pose and its p perturbations

    def evaluate(X):
        """Residuals (S, R) and Jacobians (S, R, p) of poses X (S, p)."""
        rb = residuals((X[:, None, :] + offsets[None]).reshape(-1, p)).reshape(len(X), p + 1, -1)
        r0 = rb[:, 0]
        return r0, np.swapaxes(rb[:, 1:] - r0[:, None], 1, 2) / h

    X = np.clip(np.atleast_2d(np.asarray(q0, dtype=float)), lo, hi)
    # graduated robustness: a wide loss first (the outline cost of a far pose saturates at the
    # narrow one and gives no gradient), then the nominal one
    stages = [(coarse_scale * loss_scale, coarse_iter)] if coarse_scale > 0 else []
    stages.append((loss_scale, max_iter))
    kernel_args = getattr(residuals, "kernel_args", None) if compiled else None
    if kernel_args is not None:
        # the same loop as below, compiled (numpy's per-call overhead dominates it otherwise)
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
        stages = []
    else:
        r0, J = evaluate(X)
        it = 0
    for c, n_it in stages:
        cost = robust(r0, c)
        lam = np.full(len(X), 1e-2)
        for _ in range(n_it):
            it += 1
            if it == n_multi + 1 and len(X) > 1:  # keep only the best start from here on
                k = int(np.argmin(cost))
                X, r0, J, cost, lam = X[[k]], r0[[k]], J[[k]], cost[[k]], lam[[k]]
            w = 1.0 / (1.0 + (r0 / c) ** 2)
            JW = np.swapaxes(J, 1, 2) * w[:, None, :]
            Hm = JW @ J
            g = (JW @ r0[..., None])[..., 0]
            diag = np.einsum("sii->si", Hm)
            damp = lam[:, None, None] * (diag[:, :, None] * np.eye(p) + 1e-6 * np.eye(p))
            step = np.linalg.solve(Hm + damp, -g[..., None])[..., 0]
            Xn = np.clip(X + step, lo, hi)
            rn, Jn = evaluate(Xn)
            cn = robust(rn, c)
            ok = cn < cost
            X = np.where(ok[:, None], Xn, X)
            r0 = np.where(ok[:, None], rn, r0)
            J = np.where(ok[:, None, None], Jn, J)
            cost = np.where(ok, cn, cost)
            lam = np.where(ok, np.maximum(lam / 5.0, 1e-7), lam * 8.0)
            if np.all((np.abs(step).max(-1) < xtol) | (lam > 1e6)):
                break
    cost = robust(r0)
    k = int(np.argmin(cost))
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
    return PCCFit(q, std, cost, True, int(it), "lm")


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

    Statuses: ``ok``; ``partial`` (a pose is given, but the fitted distal end lies more than
    ``partial_px`` outside the mask: the mask lost the tip, for example under an occluder, and
    the distal bend is a guess); ``ambiguous`` (a pose is given, but a bend's one-sigma exceeds
    ``max_bend_std`` [3 deg] or the fit's covariance is singular: the outline does not
    constrain it, typically the distal segment hidden behind the proximal one); ``no-input`` (neither mask nor image), ``mask-size``,
    ``empty-mask``, ``too-short`` (skeleton shorter than ``min_length_px``); with
    ``refine=False`` also ``no-depth`` (fewer than four axis points with an untruncated width on
    both sides, so no closed-form pose).

    Fit options (defaults in brackets): ``n_grid`` grid starts kept [3], ``grid_shape`` [(6, 7,
    3, 12)], ``max_iter`` [12], ``n_model`` backbone samples [37], ``hops`` distal-bend restarts
    [(0.4, 0.8)], ``coarse_scale`` [4.0], ``smooth_px`` median filter of the mask [0, off],
    ``min_piece_px`` [400], ``partial_px`` [3.0], ``early_cost`` [25: the closed-form start is
    fitted alone first and the grid is skipped when that fit's cost is at most this, about
    0.3 px RMS over the ~150 live edge residuals, the mask's quantisation; 0 fits every start
    together], ``xtol`` [1e-5 rad, LM step that counts as converged], ``hop_iter`` and
    ``hop_coarse_iter`` [as ``max_iter`` and ``coarse_iter``] for the distal-bend restarts.

    Notes
    -----
    ``extras`` of a fitted result: ``skeleton_px`` (K, 2) main path, ``curve_px`` (M, 2) the
    fitted Bezier, ``bezier_control_px``, ``bezier_rms_px``, ``points_cam`` and ``points_robot``
    (M, 3) lifted axis points (NaN where not valid), ``valid`` (M,), ``tip_px``,
    ``initial_pose`` (the closed-form pose array, where there was one), ``backbone_cam`` (37, 3)
    the fitted backbone in the camera frame, ``fit_cost``, ``fit_nfev`` (LM iterations),
    ``n_pieces``, ``tip_outside_px``, ``grid_skipped``.
    """

    name = "skeleton"

    DEFAULTS: ClassVar[dict] = {
        "degree": 5,
        "n_samples": 40,
        "refine": True,
        "min_length_px": 15.0,
        "tip_offset": 1.0,
        "tip_model_offset": 0.0,
        "use_tip": False,
        "n_outline": 60,
        "curve_stride": 2,
        "grid_stride": 6,
        "grid_shape": (6, 7, 3, 12),
        "n_model": 37,
        "grid_model": 11,
        "grid_occlusion": False,
        "smooth_px": 0,
        "min_piece_px": 400,
        "partial_px": 3.0,
        "max_bend_std": np.radians(3.0),
        "grid_loss": 3.0,
        "coarse_scale": 4.0,
        "coarse_iter": 6,
        "hop_coarse_iter": None,
        "xtol": 1e-5,
        "early_cost": 25.0,
        "max_pixels": 30000,
        "lift_start": True,
        "n_grid": 3,
        "max_iter": 12,
        "hop_iter": None,
        "hops": (0.4, 0.8),
        "joint_hops": (),
    }

    def __init__(self, scene, **options) -> None:
        super().__init__(scene, **options)
        o = self.options
        self.degree = int(o["degree"])
        self.n_samples = int(o["n_samples"])
        self.refine = bool(o["refine"])
        self.min_length_px = float(o["min_length_px"])
        self.tip_offset = float(o["tip_offset"])  # in radii, see _tip
        self.tip_model_offset = float(o["tip_model_offset"])  # radii before the end
        self.use_tip = bool(o["use_tip"])
        self.n_outline = int(o["n_outline"])
        self.curve_stride = int(o["curve_stride"])
        self.grid_stride = int(o["grid_stride"])
        self.grid_shape = tuple(int(v) for v in o["grid_shape"])
        self.n_model = int(o["n_model"])
        self.grid_model = int(o["grid_model"])
        self.grid_occlusion = bool(o["grid_occlusion"])
        self.smooth_px = int(o["smooth_px"])
        self.min_piece_px = int(o["min_piece_px"])
        self.partial_px = float(o["partial_px"])
        self.max_bend_std = float(o["max_bend_std"])
        self.grid_loss = float(o["grid_loss"])
        self.coarse_scale = float(o["coarse_scale"])
        self.coarse_iter = int(o["coarse_iter"])
        self.hop_coarse_iter = int(o["hop_coarse_iter"]) if o["hop_coarse_iter"] is not None else self.coarse_iter
        self.xtol = float(o["xtol"])
        self.early_cost = float(o["early_cost"])
        self.max_pixels = int(o["max_pixels"])
        self.use_lift_start = bool(o["lift_start"])
        self.n_grid = int(o["n_grid"])
        self.max_iter = int(o["max_iter"])
        self.hop_iter = int(o["hop_iter"]) if o["hop_iter"] is not None else self.max_iter
        self.hops = tuple(float(v) for v in o["hops"])
        self.joint_hops = tuple(tuple(map(float, v)) for v in o["joint_hops"])
        self.T_robot_cam = invert_transform(scene.T_cam_robot)
        # fixed arc lengths of the reported backbone (37) and of the distal-end check (the last 8 mm)
        L = scene.arm.length
        s_out = np.concatenate([np.linspace(0.0, L, 37), np.linspace(L - min(8.0, L), L, 5)])
        self._chain_out = _Backbone(scene.arm, s_out)
        self._project = _Projector(scene.camera)

    def _mask_of(self, frame: FlexFrame):
        if frame.mask is not None:
            return np.asarray(frame.mask)
        if frame.image is not None:
            from ..segment import segment_arm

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
        if self.smooth_px > 1:
            # a median filter of the mask removes boundary jitter of noisy masks
            k = self.smooth_px | 1
            mask = cv2.medianBlur(mask.view(np.uint8), k).view(bool)
            if not mask.any():
                return FlexResult.failed("empty-mask")
        path = skeleton_path(mask, on_border=on_border, max_pixels=self.max_pixels)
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
        extras.update(
            points_cam=np.where(valid[:, None], pts_cam, np.nan),
            points_robot=np.where(
                valid[:, None], transform_points(self.T_robot_cam, pts_cam), np.nan
            ),
            valid=valid,
        )
        starts = []
        if valid.sum() >= 4 and (self.use_lift_start or not self.refine):
            starts.append(self._closed_form(pts_cam[valid], curve[valid], tip_px, tip_ok, path))
            extras["initial_pose"] = starts[0]
        if not self.refine:
            if not starts:
                # typically the arm curls back over itself and the mask is one blob
                return FlexResult.failed("no-depth", **extras)
            return FlexResult(PCCPose.from_array(canonical_array(starts[0])), "ok", extras=extras)
        use_tip = self.use_tip and tip_ok and not path.tip_on_border
        tip_dir = None
        if use_tip:
            d = bez.tangent(np.array([1.0]))[0]
            tip_dir = d / max(np.linalg.norm(d), 1e-12)
        # pieces of the arm cut off by an occluder: other large components join the outline
        pieces, n_more = self._other_pieces(raw, mask)
        fit_mask = mask | pieces if pieces is not None else mask
        field, origin = self._edge_field(fit_mask)
        kw = dict(tip_px=tip_px if use_tip else None, tip_dir=tip_dir, origin_px=origin)
        cover = self._coverage_points(curve, contour, cborder, tip_px if tip_ok else None)
        if pieces is not None:
            pc, pb = silhouette_contour(pieces)
            cover = np.vstack([cover, pc[~pb][:: max(1, len(pc) // 20)]])
        extras["n_pieces"] = 1 + n_more
        def run(X, max_iter=self.max_iter, coarse_iter=self.coarse_iter):
            return fit_pcc_to_mask(
                arm,
                self.scene.T_cam_robot,
                cam,
                field,
                np.array(X),
                curve_px=cover,
                max_iter=max_iter,
                n_model=self.n_model,
                coarse_scale=self.coarse_scale,
                coarse_iter=coarse_iter,
                xtol=self.xtol,
                **kw,
            )

        fit = None
        if starts and self.early_cost > 0:
            # the closed-form start alone first: where its fit already sits at the noise level
            # the grid cannot do better and is skipped; otherwise the grid's starts are fitted
            # and the cheaper of the two fits is kept
            fit = run(starts)
        skip_grid = fit is not None and fit.cost <= self.early_cost
        extras["grid_skipped"] = skip_grid
        if not skip_grid and (self.n_grid > 0 or not starts):
            grid = grid_starts(
                arm,
                self.scene.T_cam_robot,
                cam,
                field,
                curve_px=cover[:: self.grid_stride],
                n_best=max(self.n_grid, 1),
                shape=self.grid_shape,
                n_model=self.grid_model,
                self_occlusion=self.grid_occlusion,
                loss_scale=self.grid_loss,
                **kw,
            )
            if fit is None:
                fit = run([*starts, *grid])
            else:
                fit_grid = run(grid)
                if fit_grid.cost < fit.cost:
                    fit = fit_grid
        if fit is None:
            fit = run(starts)
        if self.hops:
            # the distal bend is the weakly observed one (it moves the tip mostly along the
            # line of sight): restart from the fit with that bend stepped both ways
            hop = []
            for dq in self.hops:
                for sign in (1.0, -1.0):
                    x = fit.q.copy()
                    x[arm.n_segments - 1] += sign * dq
                    hop.append(x)
            for da, db in self.joint_hops:
                # the first bend traded against the second (the tip stays roughly in place)
                for sign in (1.0, -1.0):
                    x = fit.q.copy()
                    x[0] += sign * da
                    x[arm.n_segments - 1] += sign * db
                    hop.append(x)
            fit2 = run(hop, max_iter=self.hop_iter, coarse_iter=self.hop_coarse_iter)
            if fit2.cost < fit.cost:
                fit = fit2
        q, std, cost = fit.q, fit.std, fit.cost
        extras.update(fit_cost=fit.cost, fit_nfev=fit.nfev, fit_std=fit.std)
        qc = canonical_array(q)
        if std is not None and not np.all(np.isfinite(std)):
            std = None
        # the fitted tip must lie on the mask: a distal part over background means the mask
        # lost it (occluded or cut) and the distal bend is a guess
        T = self.scene.T_cam_robot
        P_out = self._chain_out(q) @ T[:3, :3].T + T[:3, 3]  # 37 backbone points, then 5 distal
        tip_out = self._tip_outside(P_out[37:], field, origin)
        extras["tip_outside_px"] = tip_out
        extras["backbone_cam"] = P_out[:37]
        status = "ok"
        n = arm.n_segments
        if tip_out > self.partial_px:
            status = "partial"
        elif not np.max(fit.std[:n]) <= self.max_bend_std:
            # a bend the outline does not constrain (typically the distal segment hidden
            # behind the proximal one when the arm curls toward the camera)
            status = "ambiguous"
        return FlexResult(PCCPose.from_array(qc), status, cost, std, extras)

    def _tip_outside(self, P_distal, field, origin) -> float:
        """How far (px) the fitted distal end (camera-frame points) lies outside the mask, 0 when on it."""
        uv = self._project(P_distal)
        H, W = self.scene.camera.shape
        inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 2) & (uv[:, 1] > 1) & (uv[:, 1] < H - 2)
        if not inside.any():
            return 0.0
        g = _bilinear(field, uv[inside, 0] - origin[0], uv[inside, 1] - origin[1])
        return float(max(0.0, -g.min()))

    def _other_pieces(self, raw, mask):
        """Union of the raw mask's other components of arm-like size (or None), and their count."""
        rest = (np.asarray(raw) > 0) & ~mask
        if not rest.any():
            return None, 0
        _, labels, stats, _ = cv2.connectedComponentsWithStats(rest.view(np.uint8), connectivity=8)
        big = np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= self.min_piece_px)[0] + 1
        if big.size == 0:
            return None, 0
        return np.isin(labels, big), int(big.size)

    def _closed_form(self, P_cam, curve_valid, tip_px, tip_ok, path):
        """Closed-form pose from lifted axis points (see :func:`initial_pose`)."""
        arm, cam = self.scene.arm, self.scene.camera
        P_rob = transform_points(self.T_robot_cam, P_cam)
        # arc lengths: 3D distances along the lifted curve, counted back from the tip
        seg = np.linalg.norm(np.diff(P_rob, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        tip_s = arm.length - self.tip_offset * arm.radius
        if tip_ok and not path.tip_on_border:
            # distance from the last valid point to the tip, at that point's depth
            gap = np.linalg.norm(P_cam[-1]) * (np.linalg.norm(tip_px - curve_valid[-1]) / cam.fx)
            s_pts = tip_s - (cum[-1] - cum) - gap
        else:
            s_pts = arm.length - (cum[-1] - cum) - arm.tip_length
        return initial_pose(arm, P_rob, s_pts)

    def _coverage_points(self, curve, contour, on_border, tip_px):
        """Mask points the model's tube must cover: skeleton curve, outline, tip (px)."""
        c = contour[~on_border]
        step = max(1, len(c) // self.n_outline)
        pts = [curve[:: self.curve_stride], c[::step]]
        if tip_px is not None:
            pts.append(np.asarray(tip_px, dtype=float)[None])
        return np.vstack(pts)

    @staticmethod
    def _edge_field(mask, margin: int = 8):
        """Signed edge distance of the mask's bounding box plus a margin, and its origin."""
        H, W = mask.shape
        bx, by, bw, bh = cv2.boundingRect(np.asarray(mask, bool).view(np.uint8))
        y0, y1 = max(by - margin, 0), min(by + bh + margin, H)
        x0, x1 = max(bx - margin, 0), min(bx + bw + margin, W)
        return signed_edge_distance(mask[y0:y1, x0:x1]), (x0, y0)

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
