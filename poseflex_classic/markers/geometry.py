"""Small vectorised geometry helpers for the marker pipeline: rotations and the OpenCV lens model.

:func:`project` is OpenCV's projection (k1, k2, p1, p2, k3, k4, k5, k6; the same formula as
``cv2.projectPoints``) written in numpy so that a whole batch of parameter vectors is projected in
one call, which is what the chain fit's finite-difference Jacobian needs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["exp_so3", "mean_rotation", "project", "rotation_angle"]


def exp_so3(w) -> np.ndarray:
    """Rodrigues' formula for rotation vectors of shape ``(..., 3)``, giving ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros((*w.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotation_angle(R) -> np.ndarray:
    """Angle of rotation matrices ``(..., 3, 3)``, radians."""
    R = np.asarray(R, dtype=float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1.0, 1.0))


def mean_rotation(Rs) -> np.ndarray:
    """Chordal L2 mean of rotations ``(k, 3, 3)`` (SVD projection of their sum)."""
    U, _, Vt = np.linalg.svd(np.sum(np.asarray(Rs, dtype=float), axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def project(K, dist, P) -> np.ndarray:
    """Project camera-frame points ``(..., 3)`` to distorted pixels ``(..., 2)`` (OpenCV model).

    Examples
    --------
    >>> K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    >>> project(K, np.zeros(5), np.array([1.0, 0.0, 10.0])).tolist()
    [60.0, 40.0]
    """
    P = np.asarray(P, dtype=float)
    k = np.zeros(8)
    dist = np.asarray(dist, dtype=float).ravel()
    if dist.size > 8 and np.any(dist[8:] != 0):
        raise ValueError("dist: thin-prism and tilt coefficients are not supported here")
    k[: min(8, dist.size)] = dist[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    z = P[..., 2]
    x, y = P[..., 0] / z, P[..., 1] / z
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    return np.stack([u, v], axis=-1)
