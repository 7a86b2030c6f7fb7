"""The kinematic-chain fit: joint angles from every visible marker corner at once.

Minimises the reprojection error of all observed corners through the whole model,

    r(q, T_cam_base) = project(K, dist, T_cam_base FK_link(q) T_link_marker c_k) - uv_k,

with ``scipy.optimize.least_squares``: Levenberg-Marquardt (``method='lm'``, MINPACK) first;
where that leaves the joint limits or leaves outlying corners, the bounded trust-region solver
(``method='trf'``) with a robust loss, so the limits hold. ``T_cam_base`` is fixed when known,
otherwise a free 6-DOF parameter
``T_cam_base = [exp(w) R0 | t]`` observed through the base markers. The Jacobian is a
finite difference computed for all parameters in one vectorised batch. The covariance of ``q``
is ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance per coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .dh import fkine_links
from .geometry import exp_so3, project
from .robot import Robot

__all__ = ["ChainFit", "fit_chain"]


@dataclass(frozen=True, eq=False)
class ChainFit:
    """Result of :func:`fit_chain`.

    ``q`` (n,) radians; ``T_cam_base`` (4, 4); ``cov_q`` (n, n) rad^2; ``rms_px`` the RMS corner
    residual; ``residuals_px`` (k,) per-marker RMS residuals in the order of ``ids``.
    """

    q: np.ndarray
    T_cam_base: np.ndarray
    cov_q: np.ndarray
    rms_px: float
    ids: tuple
    residuals_px: np.ndarray
    iterations: int
    success: bool
    reason: str


class _Problem:
    def __init__(self, robot: Robot, observed: dict, T_cam_base, T_cam_base0):
        self.robot = robot
        self.n = robot.n_joints
        self.ids = tuple(sorted(observed))
        self.free_base = T_cam_base is None
        self.T_fixed = None if self.free_base else np.asarray(T_cam_base, float)
        self.T0 = np.asarray(T_cam_base0 if self.free_base else T_cam_base, float)
        links, pts, uv = [], [], []
        for i in self.ids:
            m = robot.marker(i)
            if not self.free_base and m.link == 0:
                continue  # a known base needs no base markers
            links += [m.link] * 4
            pts.append(m.corners)
            uv.append(np.asarray(observed[i], float).reshape(4, 2))
        self.used = tuple(i for i in self.ids if self.free_base or robot.marker(i).link > 0)
        self.link_idx = np.array(links, int)
        self.pts = np.concatenate(pts)
        self.uv = np.concatenate(uv)

    @property
    def n_params(self) -> int:
        return self.n + (6 if self.free_base else 0)

    def T_cam_base(self, X: np.ndarray) -> np.ndarray:
        if not self.free_base:
            return np.broadcast_to(self.T_fixed, (*X.shape[:-1], 4, 4))
        T = np.zeros((*X.shape[:-1], 4, 4))
        T[..., :3, :3] = exp_so3(X[..., self.n : self.n + 3]) @ self.T0[:3, :3]
        T[..., :3, 3] = self.T0[:3, 3] + X[..., self.n + 3 :]
        T[..., 3, 3] = 1.0
        return T

    def residuals_batch(self, X: np.ndarray) -> np.ndarray:
        """Residuals for parameter vectors ``(B, p)``: ``(B, 2k)``."""
        L = fkine_links(self.robot.dh, X[:, : self.n])  # (B, n+1, 4, 4)
        T = self.T_cam_base(X)[:, None] @ L  # (B, n+1, 4, 4)
        Tk = T[:, self.link_idx]  # (B, K, 4, 4)
        P = np.einsum("bkij,kj->bki", Tk[..., :3, :3], self.pts) + Tk[..., :3, 3]
        uv = project(self.robot.camera.K, self.robot.camera.dist, P)
        return (uv - self.uv).reshape(X.shape[0], -1)

    def fun(self, x):
        return self.residuals_batch(x[None])[0]

    def jac(self, x):
        h = 1e-6
        X = np.repeat(x[None], self.n_params + 1, axis=0)
        X[1:] += np.eye(self.n_params) * h
        R = self.residuals_batch(X)
        return ((R[1:] - R[0]) / h).T


def fit_chain(
    robot: Robot,
    observed: dict,
    q0,
    *,
    T_cam_base=None,
    T_cam_base0=None,
    loss: str = "soft_l1",
    f_scale_px: float = 1.5,
    max_nfev: int = 60,
) -> ChainFit:
    """Fit joint angles (and the base pose where unknown) to observed marker corners.

    Parameters
    ----------
    robot : Robot
    observed : dict
        id -> ``(4, 2)`` detected corners of the markers to use.
    q0 : (n,) array_like
        Starting joint angles (clipped into the joint limits).
    T_cam_base : (4, 4) array_like, optional
        Known base pose; held fixed. When None, ``T_cam_base0`` is required and refined.
    loss, f_scale_px : str, float
        Robust loss of ``least_squares`` and its scale in pixels.

    Returns
    -------
    ChainFit
    """
    if T_cam_base is None and T_cam_base0 is None:
        raise ValueError("T_cam_base0: a starting base pose is needed when T_cam_base is unknown")
    prob = _Problem(robot, observed, T_cam_base, T_cam_base0)
    n, p = prob.n, prob.n_params
    if prob.uv.shape[0] * 2 < p:
        raise ValueError(f"{prob.uv.shape[0]} corners cannot determine {p} parameters")
    lo = np.concatenate([robot.q_min, np.full(p - n, -np.inf)])
    hi = np.concatenate([robot.q_max, np.full(p - n, np.inf)])
    eps = 1e-9
    x0 = np.zeros(p)
    x0[:n] = np.clip(np.asarray(q0, float), robot.q_min + eps, robot.q_max - eps)
    # Levenberg-Marquardt (MINPACK) first: fast, unbounded, plain least squares. Where its answer
    # leaves the joint limits or shows outlying corners, the bounded robust solve takes over.
    res = least_squares(prob.fun, x0, jac=prob.jac, method="lm", max_nfev=max_nfev, x_scale="jac")
    r = res.fun.reshape(-1, 2)
    inside = np.all(res.x[:n] >= robot.q_min) and np.all(res.x[:n] <= robot.q_max)
    if not inside or np.max(np.hypot(r[:, 0], r[:, 1])) > 3 * f_scale_px:
        x_start = np.clip(res.x, lo + eps, hi - eps) if np.all(np.isfinite(res.x)) else x0
        res = least_squares(
            prob.fun,
            x_start,
            jac=prob.jac,
            method="trf",
            bounds=(lo, hi),
            loss=loss,
            f_scale=f_scale_px,
            max_nfev=max_nfev,
            x_scale="jac",
        )
    r = prob.fun(res.x)
    J = prob.jac(res.x)
    dof = max(r.size - p, 1)
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.pinv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.nan)
    per_marker = np.sqrt(np.mean(r.reshape(-1, 4, 2) ** 2, axis=(1, 2)) * 2)
    return ChainFit(
        q=res.x[:n].copy(),
        T_cam_base=prob.T_cam_base(res.x[None])[0].copy(),
        cov_q=cov[:n, :n],
        rms_px=float(np.sqrt(np.mean(np.sum(r.reshape(-1, 2) ** 2, axis=1)))),
        ids=prob.used,
        residuals_px=per_marker,
        iterations=int(res.nfev),
        success=bool(res.success),
        reason=str(res.message),
    )
