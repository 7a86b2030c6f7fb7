"""The Kalman core of the tracker: a constant-velocity filter on PCC poses, and RTS smoothing.

A linear Kalman filter (filterpy's :func:`filterpy.kalman.predict` / :func:`~filterpy.kalman.update`)
on the state ``x = (q, dq/dt)``, ``q = (theta_1..theta_n, gamma, delta)`` (SPEC section 3), with a
constant-velocity model whose process noise is piecewise-white acceleration
(:func:`filterpy.common.Q_discrete_white_noise`, one standard deviation ``accel_std`` per
parameter, rad/s^2). The measurement of a frame is the silhouette fit
(:mod:`poseflex_classic.flex.fit.estimator`) warm-started from the filter's prediction; its noise is
the fit's one-sigma, scaled and floored (the fit's Gauss-Newton sigma is a lower bound on its
real error, which is dominated by model mismatch and local minima, not pixel noise).

Angles:

- the state's roll is continuous (never wrapped), so a track can turn through pi; each measured
  roll is unwrapped to the prediction before the update, so the residual is the wrapped one;
- the fit returns the canonical form, which flips ``(theta, delta) -> (-theta, delta + pi)`` when
  the first bend changes sign; both forms of the measurement are compared with the prediction and
  the one with the smaller Mahalanobis distance is used, so the state never jumps by pi. Outputs
  are canonical again (so where the true first bend crosses zero the *output* roll does flip, as
  SPEC's canonical form requires).

Gating: a measurement whose innovation ``y`` has ``y^T S^-1 y`` above the chi-square quantile
``gate_prob`` (``n + 2`` degrees of freedom) is rejected. A frame without a usable measurement
(failed fit, rejected fit) gets the prediction, status ``predicted``, and the predicted (grown)
one-sigma. After ``max_rejects`` consecutive rejected but otherwise good fits the track is
re-initialised from the measurement (it was the track that was wrong).

Smoothing: the Rauch-Tung-Striebel backward pass, :func:`filterpy.kalman.rts_smoother`, over the
stored posterior means and covariances. It needs no measurements (it uses only ``F``, ``Q`` and
the filter's output), so frames without a measurement, whose posterior is their prior, are
smoothed like any other.

The pure functions (:func:`constant_velocity_model`, :func:`align_measurement`,
:func:`filter_measurements`, :func:`smooth_states`) work on arrays; :class:`PoseTracker` is the
thin stateful object (filterpy's two layers). Nothing here knows the fit:
:mod:`~poseflex_classic.flex.track.branches` runs competing trackers and
:mod:`~poseflex_classic.flex.track.estimator` wires them to the silhouette fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import rts_smoother
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from ..model.arm import wrap_angle

__all__ = [
    "ACCEL_STD",
    "GN_SIGMA_SCALE",
    "SIGMA_FLOOR_DEG",
    "PoseTracker",
    "TrackStep",
    "align_measurement",
    "constant_velocity_model",
    "filter_measurements",
    "gate_threshold",
    "smooth_states",
]

# Defaults (rad/s^2, degrees, factors) for simulated 30 fps sequences. The simulated trajectories'
# accelerations have an RMS of 0.7-1.3 rad/s^2 (at most 2.3-4.1). Chosen on 24 simulated
# sequences (seeds 800-823 pooled, in benchmarks/bench_track.py's setting; 500-503, 600-603 and
# 700-703 are the benchmark's, so they stay out of the choice): on clear
# frames the fit's error is its data floor, close to a constant bias from frame to frame, which
# smoothing cannot remove, so the measurement is trusted as the fit's Gauss-Newton sigma says
# (factors 1, floors 0.05 deg) and the process noise is several times the trajectories' own so
# that the track does not lag; occluded and lost frames are caught by the gate and the RMS test.
# Against the previous (3, 4, 1.5, 5), (0.15, 0.3, 0.05, 0.1), (2, 4, 1.5, 2), the pooled beta
# median went from 0.59 to 0.53 deg and its mean from 7.5 to 7.3 deg.
ACCEL_STD = (6.0, 8.0, 3.0, 10.0)  # bends..., yaw, roll; a shorter tuple is padded with the bend value
SIGMA_FLOOR_DEG = (0.05, 0.05, 0.05, 0.05)
GN_SIGMA_SCALE = (1.0, 1.0, 1.0, 1.0)  # factors on the fit's Gauss-Newton sigma (see gn_sigma_scale)


# measurement one-sigma (rad) of a parameter the fit does not resolve: no information, but finite
# so that the filter's algebra (and the gate) treats the row as a measurement that weighs nothing
_UNMEASURED_SIGMA = 100.0


def _per_param(values, d: int, name: str) -> np.ndarray:
    """Expand a per-parameter tuple ``(bend_1, bend_2, yaw, roll)`` to ``d = n + 2`` values."""
    v = np.atleast_1d(np.asarray(values, dtype=float))
    if v.size == 1:
        return np.full(d, float(v[0]))
    if v.size == d:
        return v.copy()
    if v.size >= 3:  # (bends..., yaw, roll): pad or cut the bends with the last bend value
        bends = v[:-2]
        n = d - 2
        bends = np.concatenate([bends, np.full(max(n - bends.size, 0), bends[-1])])[:n]
        return np.concatenate([bends, v[-2:]])
    raise ValueError(f"{name} must have 1 or {d} values, got {v.size}")


def constant_velocity_model(d: int, dt: float, accel_std) -> tuple[np.ndarray, np.ndarray]:
    """Transition ``F`` and process noise ``Q`` of a constant-velocity model in ``d`` parameters.

    The state is ``(q, dq/dt)``, shape ``(2 d,)``; the acceleration is piecewise white with one
    standard deviation per parameter.

    Parameters
    ----------
    d : int
    dt : float
        Frame interval (s).
    accel_std : float or (d,) array_like
        Acceleration standard deviation (units/s^2).

    Returns
    -------
    F, Q : (2 d, 2 d) ndarray

    Examples
    --------
    >>> F, Q = constant_velocity_model(1, 0.5, 2.0)
    >>> F.tolist(), Q.round(4).tolist()
    ([[1.0, 0.5], [0.0, 1.0]], [[0.0625, 0.25], [0.25, 1.0]])
    """
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    a = _per_param(accel_std, d, "accel_std")
    F = np.eye(2 * d)
    F[:d, d:] = dt * np.eye(d)
    Q = np.kron(Q_discrete_white_noise(2, dt=dt, var=1.0), np.diag(a**2))
    return F, Q


def _equivalent(z: np.ndarray) -> np.ndarray:
    e = z.copy()
    e[:-2] = -e[:-2]
    e[-1] = e[-1] + np.pi
    return e


def align_measurement(z, q_pred, S=None) -> tuple[np.ndarray, float]:
    """The form of pose ``z`` nearest the prediction, roll unwrapped to it; and its distance.

    Both forms, ``z`` and ``(-theta, gamma, delta + pi)``, are tried; the roll of each is moved
    by a multiple of 2 pi to lie within pi of the predicted roll (so ``z - q_pred`` holds the
    wrapped residual).

    Parameters
    ----------
    z : (d,) array_like
        Measured pose.
    q_pred : (d,) array_like
        Predicted pose (roll continuous).
    S : (d, d) array_like, optional
        Innovation covariance; the distance is Mahalanobis, Euclidean without it.

    Returns
    -------
    z_aligned : (d,) ndarray
    d2 : float
        Squared distance of ``z_aligned`` to ``q_pred``.

    Examples
    --------
    >>> z, d2 = align_measurement([0.3, -0.2, 0.0, 3.0], [-0.3, 0.2, 0.0, -0.1 + 2 * np.pi])
    >>> z.round(4).tolist(), round(d2, 4)
    ([-0.3, 0.2, 0.0, 6.1416], 0.0017)
    """
    z = np.asarray(z, dtype=float)
    q_pred = np.asarray(q_pred, dtype=float)
    Si = None if S is None else np.linalg.inv(S)
    best = None
    for cand in (z.copy(), _equivalent(z)):
        cand[-1] = q_pred[-1] + wrap_angle(cand[-1] - q_pred[-1])
        y = cand - q_pred
        d2 = float(y @ y) if Si is None else float(y @ Si @ y)
        if best is None or d2 < best[1]:
            best = (cand, d2)
    return best


def gate_threshold(d: int, prob: float) -> float:
    """Chi-square quantile ``prob`` with ``d`` degrees of freedom (the Mahalanobis gate on d^2)."""
    if not 0.0 < prob < 1.0:
        raise ValueError(f"gate_prob must be in (0, 1), got {prob}")
    return float(chi2.ppf(prob, d))


@dataclass(frozen=True, eq=False)
class TrackStep:
    """One frame of a track: prior and posterior, and what happened to the measurement.

    ``x_prior, P_prior`` are the prediction; ``x, P`` the posterior (equal to the prior when no
    measurement was used); ``used`` is True when a measurement updated the state; ``reason``
    says why not (``"gated"``, the fit's status, ``"reinit"`` for a re-initialisation...);
    ``d2`` is the squared Mahalanobis distance of the measurement (NaN without one).
    """

    x_prior: np.ndarray
    P_prior: np.ndarray
    x: np.ndarray
    P: np.ndarray
    used: bool
    reason: str = "ok"
    d2: float = float("nan")


class PoseTracker:
    """A constant-velocity Kalman filter on PCC poses, filterpy-style (``x, P, F, Q, H``).

    Parameters
    ----------
    n_segments : int
    dt : float
        Frame interval (s); 1/30 for 30 fps.
    accel_std : float or array_like
        Acceleration standard deviation per parameter (rad/s^2), see :data:`ACCEL_STD`.
    vel_std0 : float
        One-sigma of the rate at initialisation (rad/s).
    gate_prob : float
        Measurements beyond this chi-square quantile are rejected.
    max_rejects : int
        Consecutive rejections after which the next measurement re-initialises the track.
    vel_damp : float
        In [0, 1]: after an update each parameter's rate is scaled by ``1 - vel_damp (1 - k)``,
        ``k = P_ii / (P_ii + R_ii)`` the measurement's weight on it (the covariance likewise), so
        a parameter the measurement barely sees (``k`` near 0: an echo of the prediction) does not
        keep drifting at its old rate. 0: the plain constant-velocity filter.

    Attributes
    ----------
    x : (2 d,) ndarray or None
        State ``(q, dq/dt)``, roll continuous; None before the first measurement.
    P : (2 d, 2 d) ndarray or None
    """

    def __init__(
        self,
        n_segments: int,
        *,
        dt: float = 1 / 30,
        accel_std=ACCEL_STD,
        vel_std0: float = 1.0,
        gate_prob: float = 0.999,
        max_rejects: int = 6,
        vel_damp: float = 0.0,
    ) -> None:
        if n_segments < 1:
            raise ValueError(f"n_segments must be >= 1, got {n_segments}")
        self.d = d = n_segments + 2
        self.dt = float(dt)
        self.F, self.Q = constant_velocity_model(d, dt, accel_std)
        self.H = np.hstack([np.eye(d), np.zeros((d, d))])
        self.vel_std0 = float(vel_std0)
        self.gate = gate_threshold(d, gate_prob)
        self.max_rejects = int(max_rejects)
        if not 0.0 <= vel_damp <= 1.0:
            raise ValueError(f"vel_damp must be in [0, 1], got {vel_damp}")
        self.vel_damp = float(vel_damp)
        self.reset()

    def reset(self) -> None:
        self.x = None
        self.P = None
        self.rejects = 0
        self.misses = 0

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def initialise(self, z, R) -> None:
        d = self.d
        self.x = np.concatenate([np.asarray(z, dtype=float), np.zeros(d)])
        self.P = np.zeros((2 * d, 2 * d))
        self.P[:d, :d] = R
        self.P[d:, d:] = np.eye(d) * self.vel_std0**2
        self.rejects = 0

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Prior of the next frame (does not change the state; :meth:`step` commits it)."""
        if self.x is None:
            raise RuntimeError("predict before the first measurement")
        return kf_predict(self.x, self.P, self.F, self.Q)

    def step(self, z=None, R=None, *, reason: str = "ok", gate_scale: float = 1.0) -> TrackStep:
        """Advance one frame with measurement ``z`` (canonical or not) and covariance ``R``.

        ``z=None`` (or a non-finite one) is a frame without a measurement; ``reason`` names why.
        ``gate_scale`` multiplies the gate's threshold for this measurement.
        Before initialisation a frame without a measurement returns a step with ``x=None``.
        """
        usable = z is not None and R is not None and np.all(np.isfinite(z)) and np.all(np.isfinite(R))
        if self.x is None:
            if not usable:
                return TrackStep(None, None, None, None, False, reason)
            self.initialise(z, R)
            self.misses = 0
            return TrackStep(self.x.copy(), self.P.copy(), self.x.copy(), self.P.copy(), True, "init")
        step = self._step(z, R, usable, reason, gate_scale)
        self.misses = 0 if step.used else self.misses + 1
        return step

    def _step(self, z, R, usable, reason, gate_scale=1.0) -> TrackStep:
        x_prior, P_prior = self.predict()
        if not usable:
            self.x, self.P = x_prior, P_prior
            return TrackStep(x_prior, P_prior, x_prior, P_prior, False, reason)
        d = self.d
        S = P_prior[:d, :d] + R
        za, d2 = align_measurement(z, x_prior[:d], S)
        if d2 > self.gate * gate_scale:
            self.rejects += 1
            if self.rejects > self.max_rejects:  # the track, not the fit, has been wrong
                za, _ = align_measurement(z, x_prior[:d])
                self.initialise(za, R)
                return TrackStep(x_prior, P_prior, self.x.copy(), self.P.copy(), True, "reinit", d2)
            self.x, self.P = x_prior, P_prior
            return TrackStep(x_prior, P_prior, x_prior, P_prior, False, "gated", d2)
        self.rejects = 0
        self.x, self.P = kf_update(x_prior, P_prior, za, R, self.H)
        if self.vel_damp:
            self._damp(P_prior, R)
        return TrackStep(x_prior, P_prior, self.x.copy(), self.P.copy(), True, "ok", d2)

    def _damp(self, P_prior, R) -> None:
        """Scale the rates by how little the measurement weighed (see ``vel_damp``)."""
        d = self.d
        p = np.diag(P_prior)[:d]
        k = p / (p + np.diag(R))  # the measurement's weight per parameter: 1 measured, 0 not
        a = np.concatenate([np.ones(d), 1.0 - self.vel_damp * (1.0 - k)])
        self.x = a * self.x
        self.P = self.P * np.outer(a, a)


def filter_measurements(zs, Rs, *, n_segments: int | None = None, **tracker_options) -> list[TrackStep]:
    """Run :class:`PoseTracker` over measurements; a NaN row of ``zs`` is a missing frame.

    Parameters
    ----------
    zs : (T, d) array_like
        Measured poses (any form; NaN rows for frames without a measurement).
    Rs : (T, d, d) or (T, d) array_like
        Measurement covariances, or one-sigmas per parameter.
    """
    zs = np.asarray(zs, dtype=float)
    Rs = np.asarray(Rs, dtype=float)
    if zs.ndim != 2:
        raise ValueError(f"zs must have shape (T, d), got {zs.shape}")
    if Rs.shape == zs.shape:
        Rs = np.einsum("ti,ij->tij", Rs**2, np.eye(zs.shape[1]))
    if Rs.shape != (*zs.shape, zs.shape[1]):
        raise ValueError(f"Rs must have shape (T, d, d) or (T, d), got {Rs.shape}")
    tr = PoseTracker(n_segments or zs.shape[1] - 2, **tracker_options)
    steps = []
    for z, R in zip(zs, Rs, strict=True):
        ok = np.all(np.isfinite(z))
        steps.append(tr.step(z if ok else None, R if ok else None, reason="ok" if ok else "missing"))
    return steps


def smooth_states(steps: list[TrackStep], F, Q) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoothing (filterpy's :func:`~filterpy.kalman.rts_smoother`) of a track.

    Steps before the track started (``x`` None) are filled by running the model backwards from
    the first smoothed state, with the covariance grown by ``Q`` per frame. A re-initialisation
    (a step whose reason is ``"reinit"`` or ``"init"``) starts a new stretch, smoothed on its
    own: the jump of the state there is not motion, and smoothed across it the jump would be
    spread back over the frames before it (by 12 degrees in roll in the test of this).

    Returns
    -------
    xs : (T, 2 d) ndarray
        Smoothed states (NaN where no step had a state, which only happens with no measurement at all).
    Ps : (T, 2 d, 2 d) ndarray
    """
    T = len(steps)
    D = F.shape[0]
    xs = np.full((T, D), np.nan)
    Ps = np.full((T, D, D), np.nan)
    live = [i for i, s in enumerate(steps) if s.x is not None]
    if not live:
        return xs, Ps
    i0 = live[0]
    starts = [i0] + [i for i in range(i0 + 1, T) if steps[i].reason in ("init", "reinit")]
    for a, b in zip(starts, [*starts[1:], T], strict=True):
        X = np.array([steps[i].x for i in range(a, b)])
        P = np.array([steps[i].P for i in range(a, b)])
        n = len(X)
        xs_s, Ps_s, _, _ = rts_smoother(X, P, np.broadcast_to(F, (n, D, D)), np.broadcast_to(Q, (n, D, D)))
        xs[a:b], Ps[a:b] = xs_s, Ps_s
    Finv = np.linalg.inv(F)
    for i in range(i0 - 1, -1, -1):  # before the first measurement: back-predict
        xs[i] = Finv @ xs[i + 1]
        Ps[i] = Finv @ Ps[i + 1] @ Finv.T + Q
    return xs, Ps
