"""Lifting the skeleton curve to 3D (depth from width) and the closed-form PCC pose.

A tube of radius ``r`` whose axis point lies at range ``rho`` subtends a half-angle ``a`` with
``sin a = r / rho``; the angle from an axis ray to the nearest silhouette ray gives ``rho`` (the
undistorted form of the paper-style ``Z = f r / w``). A closed-form PCC pose follows from the
lifted points: the bending plane through the known root, the bends from the tangent turning over
each known segment length. Its range is biased by several per cent, so the skeleton estimator
uses it only as the tube fit's first start (:mod:`.tube`).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ...camera import undistort_points
from ..model.arm import ArmConfig, canonical_array, rotation_yaw_roll

__all__ = ["initial_pose", "lift_curve", "silhouette_contour"]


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

    Examples
    --------
    >>> m = np.zeros((5, 6), bool); m[1:4, 0:3] = True
    >>> uv, b = silhouette_contour(m)
    >>> len(uv), int(b.sum())
    (8, 3)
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
    edge_px : float
        How far (px) the true edge lies beyond a contour pixel's centre.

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
    border = np.zeros(len(cu), bool) if contour_on_border is None else np.asarray(contour_on_border, bool)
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
    cl = np.where(side > 0, chord, np.inf)
    cr = np.where(side <= 0, chord, np.inf)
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
        Canonical pose array (zeros for fewer than three points).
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
    R = rotation_yaw_roll(yaw, roll).T
    xy = (P @ R.T)[:, :2]
    d = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ends = np.cumsum(arm.part_lengths)
    prev = 0.0
    for j in range(n):
        h_end = float(np.interp(ends[j + 1], s, heading))
        q[j] = np.clip(h_end - prev, -arm.bend_limit, arm.bend_limit)
        prev = h_end
    q[-2], q[-1] = yaw, roll
    return canonical_array(q)
