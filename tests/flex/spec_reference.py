"""An independent implementation of SPEC section 3 and a per-ray renderer, for checks only.

It shares no code with the package: the backbone is marched with 4x4 transforms of exact arcs,
and a pixel is on the arm when its ray meets one of the discs normal to the backbone (the tube
of SPEC is the union of those discs).
"""

from __future__ import annotations

import cv2
import numpy as np


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def backbone_ref(proximal, segments, tip, q, s_values):
    bends, yaw, roll = q[:-2], q[-2], q[-1]
    parts = [(proximal, 0.0), *list(zip(segments, bends, strict=False)), (tip, 0.0)]
    pts, tans = [], []
    for s in s_values:
        R, t = np.eye(3), np.zeros(3)
        rem = s
        for length, th in parts:
            u = min(max(rem, 0.0), length)
            if abs(th) < 1e-9:
                d, turn = np.array([u, 0, 0.0]), 0.0
            else:
                k = th / length
                d, turn = np.array([np.sin(k * u) / k, (1 - np.cos(k * u)) / k, 0.0]), k * u
            if rem <= length or (length == parts[-1][0] and th == 0.0 and rem - length < 1e-9):
                pts.append(R @ d + t)
                tans.append(R @ _rz(turn)[:, 0])
                break
            t = R @ d + t
            R = R @ _rz(th)
            rem -= length
        else:  # beyond the end
            pts.append(t)
            tans.append(R[:, 0])
    c, s_ = np.cos(yaw), np.sin(yaw)
    Ry = np.array([[c, 0, -s_], [0, 1, 0], [s_, 0, c]])  # R_y(-yaw)
    e = np.array([c, 0, s_])
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    Re = np.eye(3) * np.cos(roll) + np.sin(roll) * ex + (1 - np.cos(roll)) * np.outer(e, e)
    M = Re @ Ry
    return np.array(pts) @ M.T, np.array(tans) @ M.T


def ray_hits(K, dist, T_cam_robot, arm_doc, q, uv, step=0.1, chunk=2048):
    """True where the rays of pixels ``uv`` (N, 2) meet the tube."""
    L = arm_doc["proximal_length"] + sum(arm_doc["segment_lengths"]) + arm_doc["tip_length"]
    s = np.arange(0.0, L + 1e-9, step)
    if s[-1] < L:
        s = np.append(s, L)
    c, t = backbone_ref(arm_doc["proximal_length"], arm_doc["segment_lengths"], arm_doc["tip_length"], np.asarray(q), s)
    T = np.asarray(T_cam_robot, float)
    c = c @ T[:3, :3].T + T[:3, 3]
    t = t @ T[:3, :3].T
    r = arm_doc["radius"]
    xy = cv2.undistortPoints(np.asarray(uv, float).reshape(-1, 1, 2), np.asarray(K, float), np.asarray(dist, float),
                             None, None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12)).reshape(-1, 2)
    d = np.column_stack([xy, np.ones(len(xy))])
    ct = np.sum(c * t, axis=1)
    out = np.zeros(len(d), bool)
    for a in range(0, len(d), chunk):
        dd = d[a : a + chunk]
        dt = dd @ t.T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ct[None] / dt
            h = lam[..., None] * dd[:, None, :] - c[None]
            inside = (np.sum(h * h, -1) <= r * r) & (lam > 0)
        out[a : a + chunk] = inside.any(1)
    return out


def reference_mask(K, dist, size, T_cam_robot, arm_doc, q, roi=None, sub=1):
    """Coverage of pixels (fraction of ``sub x sub`` sub-rays that hit), over ``roi`` = (u0, v0, u1, v1)."""
    W, H = size
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, W, H)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    cov = np.zeros(uu.shape)
    for dy in offs:
        for dx in offs:
            uv = np.column_stack([uu.ravel() + dx, vv.ravel() + dy])
            cov += ray_hits(K, dist, T_cam_robot, arm_doc, q, uv).reshape(uu.shape)
    return cov / (sub * sub)
