"""Temporal tracking of the PCC pose over a sequence, and offline smoothing (method ``track``).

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
thin stateful object; :class:`TrackingEstimator` wires it to the fit behind the estimator
interface.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import rts_smoother
from filterpy.kalman import update as kf_update
from scipy.stats import chi2

from ..base import FlexEstimator, FlexFrame, FlexResult
from ..mask import signed_distance_crop
from ..model.arm import PCCPose, canonical_array, wrap_angle

__all__ = [
    "BranchTracker",
    "Measurement",
    "PoseTracker",
    "TrackStep",
    "TrackingEstimator",
    "align_measurement",
    "constant_velocity_model",
    "filter_measurements",
    "signed_distance_crop",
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


def _near(a, b, tol: float) -> bool:
    """Poses within ``tol`` (rad) in every parameter, roll compared on the circle."""
    d = np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))
    d[-1] = abs(wrap_angle(a[-1] - b[-1]))
    return bool(np.all(d < tol))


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

    def step(self, z=None, R=None, *, reason: str = "ok") -> TrackStep:
        """Advance one frame with measurement ``z`` (canonical or not) and covariance ``R``.

        ``z=None`` (or a non-finite one) is a frame without a measurement; ``reason`` names why.
        Before initialisation a frame without a measurement returns a step with ``x=None``.
        """
        usable = z is not None and R is not None and np.all(np.isfinite(z)) and np.all(np.isfinite(R))
        if self.x is None:
            if not usable:
                return TrackStep(None, None, None, None, False, reason)
            self.initialise(z, R)
            self.misses = 0
            return TrackStep(self.x.copy(), self.P.copy(), self.x.copy(), self.P.copy(), True, "init")
        step = self._step(z, R, usable, reason)
        self.misses = 0 if step.used else self.misses + 1
        return step

    def _step(self, z, R, usable, reason) -> TrackStep:
        x_prior, P_prior = self.predict()
        if not usable:
            self.x, self.P = x_prior, P_prior
            return TrackStep(x_prior, P_prior, x_prior, P_prior, False, reason)
        d = self.d
        S = P_prior[:d, :d] + R
        za, d2 = align_measurement(z, x_prior[:d], S)
        if d2 > self.gate:
            self.rejects += 1
            if self.rejects > self.max_rejects:  # the track, not the fit, has been wrong
                za, _ = align_measurement(z, x_prior[:d])
                self.initialise(za, R)
                return TrackStep(x_prior, P_prior, self.x.copy(), self.P.copy(), True, "reinit", d2)
            self.x, self.P = x_prior, P_prior
            return TrackStep(x_prior, P_prior, x_prior, P_prior, False, "gated", d2)
        self.rejects = 0
        self.x, self.P = kf_update(x_prior, P_prior, za, R, self.H)
        return TrackStep(x_prior, P_prior, self.x.copy(), self.P.copy(), True, "ok", d2)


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


@dataclass(frozen=True, eq=False)
class Measurement:
    """What one fit says about a frame, for :class:`BranchTracker`.

    ``z`` (``(d,)``, any form) and ``R`` (``(d, d)``) are None when the fit is not usable as a
    measurement (``reason`` says why); ``cost`` is the fit's cost on this frame's mask (NaN when
    there was none): the costs of competing hypotheses on the same frame are comparable.
    """

    z: np.ndarray | None
    R: np.ndarray | None
    cost: float = float("nan")
    reason: str = "ok"
    result: FlexResult | None = None


class _Hypothesis:
    """One branch: a :class:`PoseTracker` and its history (steps and fits since the sequence start)."""

    def __init__(self, tracker: PoseTracker, steps: list, fits: list, born: int) -> None:
        self.tracker = tracker
        self.steps = steps
        self.fits = fits
        self.score = 0.0
        self.last_cost = float("nan")
        self.born = born


class BranchTracker:
    """Competing :class:`PoseTracker` hypotheses on the branches a silhouette cannot tell apart.

    A silhouette often fits two poses nearly equally (the sign of a later bend, the roll mirrored
    about the view): a single track started on the wrong one stays there, since fits warm-started
    from it agree with it and the gate never fires. Here up to ``max_hypotheses`` tracks run side
    by side, each measured by its own warm-started fit; each accumulates the fit cost of its frames
    (the same mask for all, so the costs compare), and after ``window`` scored frames only the
    cheapest survives (earlier, a track more than ``margin`` above the best is dropped, and tracks
    that converge onto each other are merged). New hypotheses come from :meth:`start` (cold fit
    candidates at the start and at re-acquisition) and :meth:`spawn` (a periodic cold check).

    Parameters
    ----------
    n_segments : int
    max_hypotheses : int
    window : int
        Scored frames after which the bank is pruned to its best hypothesis.
    margin : float
        Accumulated-cost lead after which a worse hypothesis is dropped before the window ends.
    merge_tol : float
        Hypotheses whose poses agree within this (rad, every parameter) are merged.
    **tracker_options
        Passed to every :class:`PoseTracker`.
    """

    def __init__(
        self,
        n_segments: int,
        *,
        max_hypotheses: int = 3,
        window: int = 8,
        margin: float = 150.0,
        merge_tol: float = 0.05,
        **tracker_options,
    ) -> None:
        if max_hypotheses < 1:
            raise ValueError(f"max_hypotheses must be >= 1, got {max_hypotheses}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.n_segments = int(n_segments)
        self.max_hypotheses = int(max_hypotheses)
        self.window = int(window)
        self.margin = float(margin)
        self.merge_tol = float(merge_tol)
        self.tracker_options = tracker_options
        self.template = PoseTracker(n_segments, **tracker_options)
        self.reset()

    def reset(self) -> None:
        self.hyps: list[_Hypothesis] = []
        self.k = 0  # frames seen
        self.scored = 0  # frames scored since the last start / spawn
        self.pre_steps: list[TrackStep] = []  # frames before the first hypothesis
        self.pre_fits: list = []

    def skip(self, m: Measurement) -> TrackStep:
        """A frame before any hypothesis exists (no usable measurement yet)."""
        if self.hyps:
            raise RuntimeError("skip() is for frames before the first hypothesis; use step()")
        st = TrackStep(None, None, None, None, False, m.reason)
        self.pre_steps.append(st)
        self.pre_fits.append(m.result)
        self.k += 1
        return st

    # ------------------------------------------------------------------ queries

    @property
    def best(self) -> _Hypothesis | None:
        live = [h for h in self.hyps if h.tracker.initialised]
        return min(live, key=lambda h: h.score) if live else None

    @property
    def initialised(self) -> bool:
        return self.best is not None

    def predictions(self) -> list[np.ndarray]:
        """The predicted pose ``(d,)`` of every live hypothesis for the next frame."""
        d = self.template.d
        return [h.tracker.predict()[0][:d] for h in self.hyps if h.tracker.initialised]

    # ------------------------------------------------------------------ births

    def _new(self, m: Measurement, prefix: list, fprefix: list) -> _Hypothesis:
        h = _Hypothesis(PoseTracker(self.n_segments, **self.tracker_options), list(prefix), list(fprefix), self.k)
        h.tracker.step(m.z, m.R, reason=m.reason)
        x, P = h.tracker.x.copy(), h.tracker.P.copy()
        h.steps.append(TrackStep(x, P, x, P, True, "init"))
        h.fits.append(m.result)
        h.score = h.last_cost = m.cost
        return h

    def start(self, candidates: list[Measurement], warm: Measurement | None = None) -> TrackStep:
        """Begin afresh on the current frame from cold-fit ``candidates`` (best first).

        ``warm`` is the running best track's own measurement of this frame (at a re-acquisition):
        that track competes with the new ones; the others are dropped.
        """
        old = self.best
        bank = []
        if old is not None and warm is not None:
            self._advance(old, warm)
            bank.append(old)
        prefix = old.steps[: self.k] if old is not None else self.pre_steps
        fprefix = old.fits[: self.k] if old is not None else self.pre_fits
        for m in candidates:
            if len(bank) >= self.max_hypotheses:
                break
            if m.z is None or any(self._same(m.z, h) for h in bank):
                continue
            bank.append(self._new(m, prefix, fprefix))
        if not bank:  # nothing usable: advance what there is without a measurement
            m = candidates[0] if candidates else Measurement(None, None, reason="no-measurement")
            m = Measurement(None, None, m.cost, m.reason, m.result)
            return self.step([m] * len(self.hyps)) if self.hyps else self.skip(m)
        self.hyps = bank
        for h in bank:
            h.score = h.last_cost if np.isfinite(h.last_cost) else np.inf
        self.scored = 1
        self.k += 1
        return self._prune()

    def spawn(self, m: Measurement) -> bool:
        """Add a hypothesis on the frame just stepped (a cold check's find); False when not added.

        Scores restart from this frame's costs, so the newcomer competes on equal terms.
        """
        if m.z is None or self.best is None or any(self._same(m.z, h) for h in self.hyps):
            return False
        if len(self.hyps) >= self.max_hypotheses:
            worst = max(self.hyps, key=lambda h: h.score)
            self.hyps.remove(worst)
        parent = self.best
        self.k -= 1
        h = self._new(m, parent.steps[: self.k], parent.fits[: self.k])
        self.k += 1
        self.hyps.append(h)
        for g in self.hyps:
            g.score = g.last_cost if np.isfinite(g.last_cost) else np.inf
        self.scored = 1
        return True

    # ------------------------------------------------------------------ steps

    def _advance(self, h: _Hypothesis, m: Measurement) -> None:
        h.steps.append(h.tracker.step(m.z, m.R, reason=m.reason))
        h.fits.append(m.result)
        h.last_cost = m.cost

    def step(self, measurements: list[Measurement]) -> TrackStep:
        """Advance every hypothesis with its own measurement (one per entry of :attr:`hyps`)."""
        if len(measurements) != len(self.hyps):
            raise ValueError(f"need one measurement per hypothesis ({len(self.hyps)}), got {len(measurements)}")
        for h, m in zip(self.hyps, measurements, strict=True):
            self._advance(h, m)
        c = np.array([m.cost for m in measurements], dtype=float)
        if len(self.hyps) > 1 and np.any(np.isfinite(c)):
            c = np.where(np.isfinite(c), c, np.nanmax(c) + self.margin / 4)  # a failed fit scores worst
            for h, ci in zip(self.hyps, c, strict=True):
                h.score += float(ci)
            self.scored += 1
        self.k += 1
        return self._prune()

    def _same(self, z, h: _Hypothesis) -> bool:
        d = self.template.d
        za, _ = align_measurement(z, h.tracker.x[:d])
        return bool(np.all(np.abs(za - h.tracker.x[:d]) < self.merge_tol * 4))

    def _prune(self) -> TrackStep | None:
        d = self.template.d
        if len(self.hyps) > 1:
            best = self.best
            keep = [best]
            for h in sorted(self.hyps, key=lambda h: h.score):
                if h is best:
                    continue
                if h.score > best.score + self.margin or self.scored >= self.window:
                    continue
                za, _ = align_measurement(h.tracker.x[:d], best.tracker.x[:d])
                if np.all(np.abs(za - best.tracker.x[:d]) < self.merge_tol):
                    continue
                keep.append(h)
            self.hyps = keep
        b = self.best
        if b is None:
            return TrackStep(None, None, None, None, False, "no-track")
        return b.steps[-1]


class TrackingEstimator(FlexEstimator):
    """Kalman tracking of the pose over a sequence, measured by the silhouette fit (method ``track``).

    A :class:`BranchTracker` holds the running hypotheses. At the first frame with a mask, and at
    a re-acquisition (``cold_after`` frames without a used measurement), the fit's cold search is
    run and its best distinct basins (up to ``max_hypotheses``) start competing tracks, alongside
    the running one; every ``check_every`` frames a cheap cold check (the fit's coarse grid and
    short runs) looks for a basin away from every track whose cost beats the best track's, and
    spawns it. Each track is measured by the fit warm-started from its own prediction; the
    cheapest over ``window`` frames survives.

    Parameters
    ----------
    scene : Scene
    fps : float
        Frame rate of the sequence (the model's ``dt = 1 / fps``).
    smooth : bool
        Run the RTS smoother over the whole sequence in :meth:`estimate_sequence` (offline; the
        results come after the last frame). The surviving hypothesis's history is smoothed.
    accel_std : float or array_like
        Process noise: acceleration one-sigma per parameter (rad/s^2).
    sigma_scale : float
        Factor on the fit's reported one-sigma before flooring.
    sigma_floor_deg : float or array_like
        Floor of the measurement one-sigma per parameter (degrees).
    gate_prob : float
        Chi-square quantile of the innovation gate.
    max_rejects : int
        Consecutive rejected good fits after which the track re-initialises from the fit.
    max_rms_px : float
        A fit whose RMS residual exceeds this is not used as a measurement.
    cold_after : int
        Frames in a row without a used measurement after which the cold search runs again.
    unresolved_sigma_deg : float
        The cap of every measurement one-sigma (degrees), and the one-sigma of a parameter whose
        estimator reports no sigma. A parameter whose fit sigma is infinite (unresolved) is not
        measured at all (its measurement sigma is :data:`_UNMEASURED_SIGMA`), so the track
        carries its prediction on.
    max_hypotheses, window, margin :
        Of the :class:`BranchTracker`.
    check_every : int
        Frames between cold checks (0: never).
    check_ratio : float
        A cold-check basin is spawned when its cost is below this times the best track's.
    cold_starts, cold_finish : int
        Grid starts refined briefly, and distinct basins refined fully, by the cold search.
    gn_sigma_scale : float or array_like
        With the silhouette fit, the measurement sigma is its Gauss-Newton sigma times these
        factors per parameter (not the fit's own ``sigma_scale``, which is calibrated for single
        frames), then ``sigma_scale`` and the floor; tuned with the defaults above.
    fit : FlexEstimator, optional
        The per-frame measurement (default: a new ``SilhouetteFitEstimator(scene, **fit_options)``).
        With the silhouette fit, the tracker computes each frame's distance image once (cropped to
        the mask) and runs the fit's solver from every hypothesis on it; any other estimator (or
        a silhouette fit whose internals changed) is called as ``estimate(frame, init=pose)``, one
        hypothesis, cold search by ``estimate(frame)``.
    fit_options : dict, optional

    Notes
    -----
    :meth:`estimate` is one online step of the running track (call :meth:`reset` between
    sequences); :meth:`estimate_sequence` resets, then tracks the frames in order.
    """

    name = "track"
    temporal = True

    def __init__(
        self,
        scene,
        *,
        fps: float = 30.0,
        smooth: bool = False,
        accel_std=ACCEL_STD,
        sigma_scale: float = 1.0,
        sigma_floor_deg=SIGMA_FLOOR_DEG,
        gate_prob: float = 0.999,
        max_rejects: int = 6,
        max_rms_px: float = 3.0,
        cold_after: int = 6,
        unresolved_sigma_deg: float = 30.0,
        max_hypotheses: int = 3,
        window: int = 8,
        margin: float = 150.0,
        check_every: int = 10,
        check_ratio: float = 0.8,
        cold_starts: int = 6,
        cold_finish: int = 3,
        gn_sigma_scale=GN_SIGMA_SCALE,
        fit=None,
        fit_options: dict | None = None,
    ) -> None:
        super().__init__(scene)
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        n = scene.arm.n_segments
        self.d = n + 2
        self._prior_std = np.array([scene.arm.bend_limit] * n + [scene.arm.yaw_limit, np.pi / np.sqrt(3)])
        self.smooth = bool(smooth)
        self.sigma_scale = float(sigma_scale)
        self.sigma_floor = np.radians(_per_param(sigma_floor_deg, self.d, "sigma_floor_deg"))
        self.max_rms_px = float(max_rms_px)
        self.cold_after = int(cold_after)
        self.unresolved_sigma = np.radians(float(unresolved_sigma_deg))
        self.check_every = int(check_every)
        self.check_ratio = float(check_ratio)
        self.cold_starts = int(cold_starts)
        self.cold_finish = int(cold_finish)
        self._obs = None  # the current frame's cleaned mask
        self.gn_sigma_scale = _per_param(gn_sigma_scale, self.d, "gn_sigma_scale")
        if fit is None:
            from ..fit.estimator import SilhouetteFitEstimator

            fit = SilhouetteFitEstimator(scene, **{"warm_accept_px": np.inf, **(fit_options or {})})
        self.fit = fit
        self._direct = all(hasattr(fit, a) for a in ("_solve", "_sigma", "_rms", "_score_batch", "_grid"))
        self.bank = BranchTracker(
            n,
            max_hypotheses=max_hypotheses if self._direct else 1,
            window=window,
            margin=margin,
            dt=1.0 / fps,
            accel_std=accel_std,
            gate_prob=gate_prob,
            max_rejects=max_rejects,
        )
        self.tracker = self.bank.template  # F, Q, d of the model (for smoothing and callers)
        self._last_check = 0

    def reset(self) -> None:
        """Forget the running track."""
        self.bank.reset()
        self._last_check = 0

    # ------------------------------------------------------------------ measurement

    def _measurement(self, r: FlexResult) -> Measurement:
        """A fit result as a :class:`Measurement` (unusable when failed or poor)."""
        if not r.ok:
            return Measurement(None, None, r.cost, r.status, r)
        if not r.extras.get("rms_px", 0.0) <= self.max_rms_px:  # NaN too
            return Measurement(None, None, r.cost, "poor-fit", FlexResult(r.pose, "poor-fit", r.cost, r.std, r.extras))
        std = np.full(self.d, np.nan) if r.std is None else np.asarray(r.std, dtype=float)
        # no sigma reported (another estimator, say): measured, but only loosely
        std = np.where(np.isnan(std), self.unresolved_sigma, std)
        s = np.minimum(np.maximum(self.sigma_scale * std, self.sigma_floor), self.unresolved_sigma)
        # a parameter the fit reports unresolved (infinite sigma, singular curvature: a distal bend
        # hidden whichever way it bends) is not measured: its solve only echoes the start, and an
        # echo counted as a measurement frame after frame would shrink the track's sigma with no
        # information
        s = np.where(np.isinf(std), _UNMEASURED_SIGMA, s)
        return Measurement(r.pose.as_array(), np.diag(s**2), r.cost, "ok", r)

    def measure(self, frame: FlexFrame, init) -> tuple[np.ndarray | None, np.ndarray | None, FlexResult]:
        """The fit of ``frame`` warm-started at ``init`` (cold when None), as ``(z, R, fit_result)``."""
        if frame.error:
            return None, None, FlexResult.failed(frame.error)
        m = self._measurement(self._call_fit(frame, init))
        return m.z, m.R, m.result

    def _call_fit(self, frame, init) -> FlexResult:
        try:
            # the fit divides by its active-point weight, which is 0 when nothing projects into the
            # image: a NaN RMS (caught later), not a warning
            with np.errstate(invalid="ignore", divide="ignore"):
                return self.fit.estimate(frame, init=init) if init is not None else self.fit.estimate(frame)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            return FlexResult.failed(f"error: {str(exc)[:60]}")

    def _prepare(self, frame: FlexFrame):
        """The frame's distance image for the fit's solver, or ``(None, reason)``."""
        self._obs = None  # the cleaned mask of this frame only
        if frame.error:
            return None, frame.error
        if frame.mask is None:
            return None, "no-mask"
        mask = np.asarray(frame.mask, dtype=bool)
        if mask.shape != self.scene.camera.shape:
            return None, f"mask-shape {mask.shape[1]}x{mask.shape[0]}"
        area = int(mask.sum())
        if area == 0:
            return None, "empty-mask"
        if area < getattr(self.fit, "min_area_px", 0):
            return None, "tiny-mask"
        from ..fit import estimator as sf

        mask = sf.clean_mask(mask) if hasattr(sf, "clean_mask") else mask
        self._obs = mask
        smooth = getattr(self.fit, "sdf_smooth_px", 0.0)
        return signed_distance_crop(mask, pad=getattr(sf, "_PAD", 48), smooth_px=smooth), "ok"

    def _solution(self, sol) -> Measurement:
        """A solver result ``(q, cost, res, J, act, iters)`` of the fit as a measurement."""
        q, cost, res, J, act, iters = sol
        if not np.all(np.isfinite(q)) or not np.isfinite(cost):
            return Measurement(
                None, None, float("nan"), "solver-failed: non-finite", FlexResult.failed("solver-failed")
            )
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = self.fit._rms(sol)
            std = self.fit._sigma(res, J, act)
            # the tracker's own factors on the Gauss-Newton sigma (the fit's are calibrated for
            # single frames; a track needs its errors' correlation from frame to frame)
            fs = np.asarray(getattr(self.fit, "sigma_scale", 1.0), dtype=float)
            std = std / fs * self.gn_sigma_scale
        extras = {"rms_px": rms, "iterations": iters, "active_points": int(act.sum())}
        return self._measurement(FlexResult(PCCPose.from_array(q).canonical(), "ok", float(cost), std, extras))

    def _warm(self, q0, sdf) -> Measurement:
        try:
            with np.errstate(invalid="ignore", divide="ignore"):
                # with the fit's bend prior: a bend the mask does not show goes straight
                return self._solution(self.fit._solve(np.asarray(q0, dtype=float), sdf, prior=True))
        except (np.linalg.LinAlgError, ValueError, ArithmeticError, RuntimeError) as exc:
            reason = f"solver-failed: {str(exc)[:50]}"
            return Measurement(None, None, float("nan"), reason, FlexResult.failed(reason))

    def _grid_starts(self, sdf, avoid=(), k: int = 4) -> list[np.ndarray]:
        """The ``k`` best distinct grid poses of the fit's coarse search, away from ``avoid``."""
        grid = self.fit._grid
        with np.errstate(invalid="ignore", divide="ignore"):
            costs = self.fit._score_batch(grid, sdf)
        picked = []
        for j in np.argsort(costs):
            g = grid[j]
            if any(_near(g, p, 0.5) for p in (*picked, *avoid)):
                continue
            picked.append(g)
            if len(picked) >= k:
                break
        return picked

    def _cold(self, frame, sdf) -> list[Measurement]:
        """Distinct basins of the cold search, cheapest first (the fit's own search, kept whole)."""
        if not self._direct:
            return [self._measurement(self._call_fit(frame, None))]
        starts = self._grid_starts(sdf, k=self.cold_starts)
        if hasattr(self.fit, "_skeleton_starts"):
            try:
                starts = list(self.fit._skeleton_starts(frame)) + starts
            except Exception:  # an optional helper must not break the track
                pass
        with np.errstate(invalid="ignore", divide="ignore"):
            runs = sorted((self.fit._solve(q, sdf, max_iter=6) for q in starts), key=lambda r: r[1])
            finished = []
            for r in runs:
                if any(_near(r[0], f[0], 0.05) for f in finished):
                    continue
                f = self.fit._solve(r[0], sdf)
                finished.append(f if f[1] <= r[1] else r)
                if len(finished) >= self.cold_finish:
                    break
        out = sorted((self._solution(f) for f in finished), key=lambda m: m.cost)
        lead = self._fit_pick(frame)
        if lead is not None:  # the fit's own pick first, the other basins after it
            out = [lead] + [m for m in out if m.z is None or not _near(m.z, lead.z, 0.05)]
        return out or [Measurement(None, None, reason="solver-failed")]

    def _fit_pick(self, frame) -> Measurement | None:
        """The silhouette fit's own cold pick (its basins told apart by their rendered masks).

        Run on the whole distance image, as the fit does; None when the fit has no such search.
        """
        if self._obs is None or not hasattr(self.fit, "_cold_search"):
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            m = self._solution(self.fit._cold_search(frame, self._obs))
        return m if m.z is not None else None

    def _check(self, sdf) -> Measurement | None:
        """A basin away from every track, cheaper than the best track by ``check_ratio``; or None."""
        best = self.bank.best
        if best is None or not np.isfinite(best.last_cost):
            return None
        avoid = [canonical_array(h.tracker.x[: self.d]) for h in self.bank.hyps]
        avoid += [_equivalent(a) for a in avoid]
        with np.errstate(invalid="ignore", divide="ignore"):
            runs = [self.fit._solve(q, sdf, max_iter=6) for q in self._grid_starts(sdf, avoid, k=2)]
        runs = [r for r in runs if np.isfinite(r[1]) and r[1] < self.check_ratio * best.last_cost]
        if not runs:
            return None
        r = min(runs, key=lambda r: r[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            f = self.fit._solve(r[0], sdf)
        m = self._solution(f if f[1] <= r[1] else r)
        return m if m.z is not None and m.cost < self.check_ratio * best.last_cost else None

    # ------------------------------------------------------------------ steps

    def _step(self, frame: FlexFrame) -> tuple[TrackStep, FlexResult]:
        bank = self.bank
        best = bank.best
        if self._direct:
            sdf, reason = self._prepare(frame)
            if sdf is None:
                m = Measurement(None, None, reason=reason, result=FlexResult.failed(reason))
                step = bank.step([m] * len(bank.hyps)) if bank.hyps else bank.skip(m)
                return step, m.result
        else:
            sdf = None
            if frame.error:
                m = Measurement(None, None, reason=frame.error, result=FlexResult.failed(frame.error))
                step = bank.step([m] * len(bank.hyps)) if bank.hyps else bank.skip(m)
                return step, m.result

        def warm(h: _Hypothesis) -> Measurement:  # the fit warm-started at h's prediction
            q_pred = h.tracker.predict()[0][: self.d]
            if self._direct:
                return self._warm(q_pred, sdf)
            return self._measurement(self._call_fit(frame, PCCPose.from_array(q_pred)))

        tr = best.tracker if best is not None else None
        if tr is None or tr.misses >= self.cold_after or tr.rejects >= tr.max_rejects:
            step = bank.start(self._cold(frame, sdf), warm(best) if best is not None else None)
            self._last_check = bank.k
        else:
            step = bank.step([warm(h) for h in bank.hyps])
            if self._direct and self.check_every and bank.k - self._last_check >= self.check_every:
                self._last_check = bank.k
                m = self._check(sdf)
                if m is not None:
                    bank.spawn(m)
                    step = bank._prune()
        b = bank.best
        fr = (b.fits[-1] if b is not None else bank.pre_fits[-1]) or FlexResult.failed(step.reason)
        return step, fr

    def _result(self, step: TrackStep, fr: FlexResult, x=None, P=None) -> FlexResult:
        d = self.d
        x = step.x if x is None else x
        P = step.P if P is None else P
        extras = {"measurement": fr.status, "track": step.reason, "d2": step.d2}
        if fr.pose is not None:
            extras["fit_pose"] = fr.pose
        if x is None:
            # no measurement yet (the sequence starts with lost frames): the filter's prior,
            # the straight arm with a one-sigma of the joint range, reported as predicted
            extras["track"] = "prior"
            return FlexResult(PCCPose.from_array(np.zeros(d)), "predicted", float("nan"), self._prior_std, extras)
        if not np.all(np.isfinite(x)):
            return FlexResult.failed(fr.status if fr.status != "ok" else "no-track", **extras)
        pose = PCCPose.from_array(canonical_array(x[:d]))
        # never reported as more uncertain than the joint range (an unmeasured parameter's variance is huge)
        std = np.minimum(np.sqrt(np.maximum(np.diag(P)[:d], 0.0)), self._prior_std)
        extras["state"] = np.asarray(x).copy()
        if step.used:
            return FlexResult(pose, "ok", fr.cost, std, extras)
        return FlexResult(pose, "predicted", float("nan"), std, extras)

    def estimate(self, frame: FlexFrame) -> FlexResult:
        """One online step of the running track (see the class notes)."""
        step, fr = self._step(frame)
        return self._result(step, fr)

    def safe_estimate(self, frame: FlexFrame) -> FlexResult:
        return self.estimate(frame)  # measure() already turns a bad frame into a missing measurement

    def estimate_sequence(self, frames: Iterable[FlexFrame]) -> Iterator[FlexResult]:
        """Track the frames in order (from a fresh track); smoothed at the end when ``smooth``."""
        self.reset()
        if not self.smooth:
            for frame in frames:
                yield self.estimate(frame)
            return
        for frame in frames:
            self._step(frame)
        b = self.bank.best
        steps = b.steps if b is not None else self.bank.pre_steps
        fits = [
            f or FlexResult.failed(s.reason)
            for s, f in zip(steps, b.fits if b is not None else self.bank.pre_fits, strict=True)
        ]
        xs, Ps = smooth_states(steps, self.tracker.F, self.tracker.Q)
        for s, fr, x, P in zip(steps, fits, xs, Ps, strict=True):
            yield self._result(s, fr, x, P)
