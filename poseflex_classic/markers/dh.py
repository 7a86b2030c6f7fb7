"""Standard (distal) Denavit-Hartenberg forward kinematics, vectorised.

SPEC section 4: ``T_i = Rz(q_i + theta_offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. A DH table is an
``(n, 4)`` array with columns ``a, alpha, d, theta_offset`` (the order of the keys in
``robot.yaml``); joint angles ``q`` are ``(n,)`` or ``(m, n)`` radians; lengths are mm.
Link 0 is the base; link ``i`` carries the DH frame after joint ``i``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_dh", "dh_matrix", "fkine", "fkine_links"]


def check_dh(dh) -> np.ndarray:
    """Convert a DH table to a float ``(n, 4)`` array (``a, alpha, d, theta_offset``)."""
    dh = np.asarray(dh, dtype=float)
    if dh.ndim != 2 or dh.shape[1] != 4 or dh.shape[0] < 1:
        raise ValueError(f"dh must have shape (n, 4) with n >= 1, got {dh.shape}")
    if not np.all(np.isfinite(dh)):
        raise ValueError("dh must be finite")
    return dh


def dh_matrix(theta, d, a, alpha) -> np.ndarray:
    """``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` for broadcastable arrays, shape ``(..., 4, 4)``.

    Examples
    --------
    >>> dh_matrix(0.0, 1.0, 2.0, 0.0)[:3, 3].tolist()
    [2.0, 0.0, 1.0]
    """
    theta, d, a, alpha = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (theta, d, a, alpha))
    )
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    T = np.zeros((*theta.shape, 4, 4))
    T[..., 0, 0] = ct
    T[..., 0, 1] = -st * ca
    T[..., 0, 2] = st * sa
    T[..., 0, 3] = a * ct
    T[..., 1, 0] = st
    T[..., 1, 1] = ct * ca
    T[..., 1, 2] = -ct * sa
    T[..., 1, 3] = a * st
    T[..., 2, 1] = sa
    T[..., 2, 2] = ca
    T[..., 2, 3] = d
    T[..., 3, 3] = 1.0
    return T


def _check_q(q, n: int) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (n,) or q.ndim not in (1, 2):
        raise ValueError(f"q must have shape ({n},) or (m, {n}), got {q.shape}")
    return q


def fkine_links(dh, q) -> np.ndarray:
    """``T_base_link`` for links 0..n.

    Parameters
    ----------
    dh : (n, 4) array_like
        ``a, alpha, d, theta_offset`` per joint.
    q : (n,) or (m, n) array_like
        Joint angles, radians.

    Returns
    -------
    T : (n + 1, 4, 4) or (m, n + 1, 4, 4) ndarray
        ``T[..., 0]`` is the identity (the base), ``T[..., i]`` the frame after joint i.

    Examples
    --------
    >>> T = fkine_links([[10.0, 0.0, 0.0, 0.0], [5.0, 0.0, 0.0, 0.0]], [np.pi / 2, 0.0])
    >>> T[2, :3, 3].round(6).tolist()
    [0.0, 15.0, 0.0]
    """
    dh = check_dh(dh)
    q = _check_q(q, dh.shape[0])
    A = dh_matrix(q + dh[:, 3], dh[:, 2], dh[:, 0], dh[:, 1])  # (..., n, 4, 4)
    out = np.empty((*q.shape[:-1], dh.shape[0] + 1, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    for i in range(dh.shape[0]):
        out[..., i + 1, :, :] = out[..., i, :, :] @ A[..., i, :, :]
    return out


def fkine(dh, q, tool=None) -> np.ndarray:
    """``T_base_ee``: the end-effector frame, ``(4, 4)`` or ``(m, 4, 4)``.

    ``tool`` maps the last DH frame to the end effector (identity when None).

    Examples
    --------
    >>> fkine([[10.0, 0.0, 0.0, 0.0]], [0.0], tool=np.diag([1.0, 1, 1, 1]))[:3, 3].tolist()
    [10.0, 0.0, 0.0]
    """
    T = fkine_links(dh, q)[..., -1, :, :]
    if tool is not None:
        T = T @ np.asarray(tool, dtype=float)
    return T
