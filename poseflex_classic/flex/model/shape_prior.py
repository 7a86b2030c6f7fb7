"""The flexible-arm paper's 3D shape prior (its function A, Eq. 6-10), and the tube's surface.

The paper's learned method deforms a point-cloud prior of the arm built from the PCC model:

1. control points on each bending segment at angles ``theta_i ~ U(0, theta_j)`` (equivalently
   arc fractions ``u ~ U(0, 1)``), chained from segment to segment (Eq. 8-9);
2. the chain is yawed and rolled (Eq. 7 and 10); SPEC's yaw is a rotation, the paper's Eq. 7 a
   shear (``yaw_model="shear"``, see :mod:`poseflex_classic.flex.model.arm`);
3. ``n_cyl`` points on the cylinder of radius ``r`` between each pair of consecutive control
   points, each labelled with its part (0 proximal, 1..n the segments, n + 1 the tip);

and the network's centres are drawn from that cloud by farthest-point sampling.

:func:`tube_surface` samples the solid tube of SPEC section 3 (side and flat end discs) densely
and deterministically, for plots and for checks against the renderer.
"""

from __future__ import annotations

import numpy as np

from .arm import ArmConfig, arm_frames

__all__ = ["farthest_point_sampling", "shape_prior", "tube_surface"]


def shape_prior(
    arm: ArmConfig,
    pose,
    *,
    n_control: int = 8,
    n_cyl: int = 64,
    yaw_model: str = "spec",
    rng=None,
):
    """Point cloud of the arm from random control points (the paper's function A).

    Parameters
    ----------
    arm : ArmConfig
    pose : PCCPose or (n + 2,) array_like
    n_control : int
        Random control points per bending segment (plus the part ends).
    n_cyl : int
        Points sampled on each cylinder between consecutive control points.
    yaw_model : {'spec', 'shear'}
    rng : int or numpy Generator, optional

    Returns
    -------
    points : (M, 3) ndarray
        Robot frame, mm.
    labels : (M,) int ndarray
        Part of each point: 0 proximal, 1..n segments, n + 1 tip.
    control : (C, 3) ndarray
        The control points, in order along the arm.

    Examples
    --------
    >>> from poseflex_classic.flex.model.arm import ArmConfig, PCCPose
    >>> arm = ArmConfig((18.0, 16.0), 5.0, 6.0, 2.0)
    >>> pts, lab, ctrl = shape_prior(arm, PCCPose((0.5, -0.3), 0.1, 1.0), rng=0)
    >>> pts.shape[1], sorted(set(lab.tolist()))
    (3, [0, 1, 2, 3])
    """
    if n_control < 0 or n_cyl < 1:
        raise ValueError(f"n_control must be >= 0 and n_cyl >= 1, got {n_control}, {n_cyl}")
    rng = np.random.default_rng(rng)
    starts, lengths = arm.part_starts, arm.part_lengths
    s_ctrl, part = [], []
    for k, (s0, length) in enumerate(zip(starts, lengths, strict=True)):
        if length <= 0:
            continue
        inner = []
        if 1 <= k <= arm.n_segments:  # theta_i ~ U(0, theta_j): arc fraction u = theta_i / theta_j
            inner = np.sort(rng.uniform(0.0, 1.0, n_control)) * length
        local = np.concatenate([[0.0], inner, [length]])
        s_ctrl.append(s0 + local)
        part.append(np.full(local.size, k))
    s_all = np.concatenate(s_ctrl)
    part_all = np.concatenate(part)
    P, F = arm_frames(arm, pose, s_all, yaw_model=yaw_model)
    pts, labels = [], []
    for i in range(len(s_all) - 1):
        if part_all[i] != part_all[i + 1]:
            continue  # the end of one part and the start of the next are the same point
        a, b = P[i], P[i + 1]
        axis = b - a
        L = np.linalg.norm(axis)
        if L < 1e-9:
            continue
        t = axis / L
        n = F[i][:, 1] - np.dot(F[i][:, 1], t) * t
        n /= np.linalg.norm(n)
        bvec = np.cross(t, n)
        h = rng.uniform(0.0, 1.0, n_cyl)
        phi = rng.uniform(0.0, 2 * np.pi, n_cyl)
        ring = np.cos(phi)[:, None] * n + np.sin(phi)[:, None] * bvec
        pts.append(a + h[:, None] * axis + arm.radius * ring)
        labels.append(np.full(n_cyl, part_all[i]))
    control = P[np.r_[True, np.diff(s_all) > 0]]
    return np.concatenate(pts), np.concatenate(labels), control


def farthest_point_sampling(points, m: int, *, start: int = 0) -> np.ndarray:
    """Indices of ``m`` points chosen by farthest-point sampling.

    Parameters
    ----------
    points : (N, d) array_like
    m : int
        Number of centres, ``1 <= m <= N``.
    start : int
        Index of the first centre.

    Returns
    -------
    idx : (m,) int ndarray

    Examples
    --------
    >>> farthest_point_sampling([[0, 0], [1, 0], [10, 0], [5, 0]], 3).tolist()
    [0, 2, 3]
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2:
        raise ValueError(f"points must have shape (N, d), got {p.shape}")
    if not 1 <= m <= len(p):
        raise ValueError(f"m must be in [1, {len(p)}], got {m}")
    idx = np.empty(m, dtype=int)
    idx[0] = start
    d = np.sum((p - p[start]) ** 2, axis=1)
    for i in range(1, m):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.sum((p - p[idx[i]]) ** 2, axis=1))
    return idx


def tube_surface(arm: ArmConfig, pose, *, step_mm: float = 0.5, n_around: int = 32, n_cap_rings: int = 4):
    """Dense samples of the solid tube's surface: the side and both flat end discs.

    Returns
    -------
    points : (M, 3) ndarray
        Robot frame, mm.
    normals : (M, 3) ndarray
        Outward unit normals.
    """
    k = max(int(np.ceil(arm.length / step_mm)) + 1, 2)
    s = np.linspace(0.0, arm.length, k)
    P, F = arm_frames(arm, pose, s)
    a = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(a)[None, :, None] * F[:, None, :, 1] + np.sin(a)[None, :, None] * F[:, None, :, 2]
    side = P[:, None, :] + arm.radius * ring
    pts, nrm = [side.reshape(-1, 3)], [ring.reshape(-1, 3)]
    for end, sign in ((0, -1.0), (-1, 1.0)):
        for rr in np.linspace(0.0, arm.radius, n_cap_rings + 1)[:-1]:
            disc = P[end] + rr * ring[end]
            pts.append(disc)
            nrm.append(np.repeat(sign * F[end][None, :, 0], len(disc), axis=0))
    return np.concatenate(pts), np.concatenate(nrm)
