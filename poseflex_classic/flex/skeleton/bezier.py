"""Robust Bezier fitting of ordered 2D points (the skeleton estimator's curve model).

The flexible-arm paper fits the arm's skeleton with a Bezier curve before lifting it to 3D. Here
the curve of degree ``d`` has control points ``C`` (shape ``(d + 1, 2)``) and is evaluated through
the Bernstein basis, ``B(t) C``. The fit alternates two steps:

1. control points by robust least squares (a Huber loss by iteratively reweighted linear
   least squares, so skeleton spurs and mask bumps count linearly, not quadratically), the
   parameters fixed;
2. parameters ``t_i`` refined by Gauss-Newton projection of each point onto the curve.

The parameters start from the chord length of the ordered points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["BezierFit", "bernstein", "bezier_points", "fit_bezier"]


@lru_cache(maxsize=32)
def _binomials(degree: int) -> np.ndarray:
    out = np.array([math.comb(degree, k) for k in range(degree + 1)], dtype=float)
    out.flags.writeable = False
    return out


def bernstein(t, degree: int) -> np.ndarray:
    """Bernstein basis, shape ``(len(t), degree + 1)``.

    Examples
    --------
    >>> bernstein([0.0, 0.5, 1.0], 2).tolist()
    [[1.0, 0.0, 0.0], [0.25, 0.5, 0.25], [0.0, 0.0, 1.0]]
    """
    t = np.asarray(t, dtype=float).reshape(-1, 1)
    k = np.arange(degree + 1)[None, :]
    return _binomials(degree) * t**k * (1.0 - t) ** (degree - k)


def bezier_points(control, t) -> np.ndarray:
    """Points ``(M, D)`` of the Bezier curve with ``control`` ``(d + 1, D)`` at ``t``."""
    control = np.asarray(control, dtype=float)
    return bernstein(t, control.shape[0] - 1) @ control


def _derivative_control(control: np.ndarray) -> np.ndarray:
    d = control.shape[0] - 1
    return d * np.diff(control, axis=0)


@dataclass(frozen=True, eq=False)
class BezierFit:
    """A fitted Bezier curve.

    Attributes
    ----------
    control : (d + 1, 2) ndarray
        Control points.
    t : (K,) ndarray
        Parameter of each fitted point.
    residual : (K,) ndarray
        Distance of each point from the curve (the points' units).
    rms : float
        Root-mean-square of ``residual``.
    """

    control: np.ndarray
    t: np.ndarray
    residual: np.ndarray
    rms: float

    def __call__(self, t) -> np.ndarray:
        return bezier_points(self.control, t)

    def tangent(self, t) -> np.ndarray:
        """Derivative ``dB/dt`` at ``t``, shape ``(M, 2)``."""
        return bezier_points(_derivative_control(self.control), t)

    def sample(self, n: int = 100) -> np.ndarray:
        """``n`` points at evenly spaced parameters, shape ``(n, 2)``."""
        return self(np.linspace(0.0, 1.0, n))


def _chord_params(points: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return s / s[-1] if s[-1] > 0 else np.linspace(0.0, 1.0, len(points))


def _project(control: np.ndarray, points: np.ndarray, t: np.ndarray, steps: int = 2) -> np.ndarray:
    d1 = _derivative_control(control)
    d2 = _derivative_control(d1)
    for _ in range(steps):
        diff = bezier_points(control, t) - points
        tan = bezier_points(d1, t)
        acc = bezier_points(d2, t)
        g = np.einsum("ij,ij->i", diff, tan)
        h = np.einsum("ij,ij->i", tan, tan) + np.einsum("ij,ij->i", diff, acc)
        step = np.where(h > 1e-12, g / np.maximum(h, 1e-12), 0.0)
        t = np.clip(t - step, 0.0, 1.0)
    return t


def _weighted_lstsq(B: np.ndarray, p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Control points minimising ``sum w_i |B_i C - p_i|^2``: the (d + 1)-square normal equations
    (the Bernstein basis on [0, 1] is well conditioned at these degrees), lstsq if singular."""
    Bw = B * w[:, None]
    try:
        return np.linalg.solve(Bw.T @ B, Bw.T @ p)
    except np.linalg.LinAlgError:
        sw = np.sqrt(w)[:, None]
        return np.linalg.lstsq(B * sw, p * sw, rcond=None)[0]


def fit_bezier(
    points, degree: int = 5, *, f_scale: float = 1.0, n_refine: int = 2, n_irls: int = 4
) -> BezierFit:
    """Fit a Bezier curve to ordered points by Huber-robust least squares.

    Parameters
    ----------
    points : (K, 2) array_like
        Ordered points (for example skeleton pixels from root to tip), K > degree.
    degree : int
        Degree of the curve, >= 1.
    f_scale : float
        Huber threshold in the points' units: residuals above it count linearly.
    n_refine : int
        Alternations of parameter projection and control-point refit.
    n_irls : int
        Reweighting rounds of the Huber fit per alternation.

    Returns
    -------
    BezierFit

    Raises
    ------
    ValueError
        If ``points`` is not ``(K, 2)`` with ``K > degree``.

    Examples
    --------
    >>> t = np.linspace(0, 1, 30)
    >>> fit = fit_bezier(np.column_stack([10 * t, 5 * t**2]), degree=2)
    >>> bool(fit.rms < 0.05)  # chord-length parameters are refined slowly, not exactly
    True
    >>> bool(fit_bezier(np.column_stack([10 * t, 5 * t]), degree=2).rms < 1e-9)
    True
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (K, 2), got {p.shape}")
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    if len(p) <= degree:
        raise ValueError(f"points must hold more than degree = {degree} points, got {len(p)}")
    t = _chord_params(p)
    B = bernstein(t, degree)
    control = _weighted_lstsq(B, p, np.ones(len(p)))
    for _ in range(max(int(n_refine), 0) + 1):
        B = bernstein(t, degree)
        # Huber by iteratively reweighted least squares (weight min(1, f_scale / |residual|)
        # per point, both coordinates alike); a few rounds suffice from the plain fit
        for _ in range(n_irls):
            r = np.sqrt(((B @ control - p) ** 2).sum(1))
            w = np.minimum(1.0, f_scale / np.maximum(r, 1e-12))
            control = _weighted_lstsq(B, p, w)
        t = _project(control, p, t)
    res = np.linalg.norm(bezier_points(control, t) - p, axis=1)
    return BezierFit(control, t, res, float(np.sqrt(np.mean(res**2))))
