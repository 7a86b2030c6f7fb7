"""Temporal tracking of the PCC pose over a sequence, and offline smoothing (method ``track``).

The measurement of a frame is the silhouette fit's solver
(:class:`~poseflex_classic.flex.fit.solver.SilhouetteSolver`, through its public steps only)
warm-started from each hypothesis's prediction; its noise is the fit's Gauss-Newton one-sigma,
scaled and floored (a lower bound on its real error, which is dominated by model mismatch and
local minima, not pixel noise). The filter, the gate, the branch bank and the smoother are in
:mod:`~poseflex_classic.flex.track.kalman` and :mod:`~poseflex_classic.flex.track.branches`; their
notes (angles, gating, smoothing) hold here.

Re-acquisition (issue 19). Each measurement carries its mask misfit: the pixels where the mask
rendered at its pose and the observed one disagree (``solver.pixel_misfit``), per pixel of the
arm's projected outline (``2 length_px + 2 pi radius_px`` of
:func:`~poseflex_classic.flex.model.scales.scene_scales`), so it reads as a mean outline offset
in px on every scene; the thresholds on it are fractions of the projected radius. A measurement
the Mahalanobis gate rejects is not dropped when its misfit is low (``good_misfit`` radii): after
``reacquire_after`` such frames in a row the track re-initialises on the latest (the mask says
the track, not the fit, is wrong). A measurement that passes the gate but misfits the mask
(occlusion, a wrong basin) weighs less (its covariance grows with the misfit squared), and
``cold_after`` frames in a row without a well-fitting used measurement run the cold search,
whose basins compete with the running track on their misfit. Hypotheses are scored by misfit.

A frame whose processing raises is a row all the same: ``predicted`` from the motion model when
a track exists, else failed with ``solver: <reason>``; the bank is restored to its state before
the frame, so the sequence goes on.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable, Iterator

import cv2
import numpy as np

from ..base import OK, POOR_FIT, FlexEstimator, FlexFrame, FlexResult, observed_mask, solver_failed
from ..fit.estimator import SilhouetteFitEstimator
from ..fit.solver import FitSolution, poses_close
from ..mask import clean_mask
from ..model.arm import PCCPose, canonical_array
from ..model.scales import scene_scales
from ..segment import ArmSegmenter
from ..sim.render import render_coverage_box, render_mask_coarse
from .branches import BranchTracker, Measurement
from .kalman import (
    ACCEL_STD,
    GN_SIGMA_SCALE,
    SIGMA_FLOOR_DEG,
    TrackStep,
    _equivalent,
    _per_param,
    align_measurement,
    smooth_states,
)

__all__ = ["TrackingEstimator"]

# measurement one-sigma (rad) of a parameter the fit does not resolve: no information, but finite
# so that the filter's algebra (and the gate) treats the row as a measurement that weighs nothing
_UNMEASURED_SIGMA = 100.0
# misfit (mean outline offset, px) that pixel quantisation alone gives: the least good_misfit
_MISFIT_FLOOR_PX = 0.3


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
        Consecutive gated measurements (whatever their misfit) after which the cold search runs.
    reacquire_after : int
        Consecutive gated measurements that fit the mask well (misfit below ``good_misfit``) after
        which the track re-initialises on the latest.
    good_misfit : float
        Misfit (mean outline offset, in projected radii) below which a measurement explains the
        mask; above it its covariance is inflated by ``(misfit / good)^2``. Never below 0.3 px
        (what the pixel grid alone gives).
    bad_misfit : float
        Misfit (radii) above which a used measurement does not count as fitting the mask (see
        ``cold_after``).
    good_gate_scale : float
        Factor on the gate's threshold for a measurement whose misfit is below ``good_misfit``.
    max_rms : float
        A fit whose RMS residual exceeds this many projected radii is not used as a measurement.
    cold_after : int
        Frames in a row (with a mask) without a used measurement that fits the mask (misfit
        below ``bad_misfit``) after which the cold search runs again; its basins compete with
        the running track on their misfit. A search after which the running track stays best
        doubles the wait for the next (up to 16 times; a long occlusion), a well-fitting frame
        resets it.
    unresolved_sigma_deg : float
        The cap of every measurement one-sigma (degrees), and the one-sigma of a parameter whose
        estimator reports no sigma. A parameter whose fit sigma is infinite (unresolved) is not
        measured at all (its measurement sigma is :data:`_UNMEASURED_SIGMA`), so the track
        carries its prediction on.
    max_hypotheses, window :
        Of the :class:`BranchTracker`.
    margin : float
        The bank's accumulated-score lead after which a worse hypothesis is dropped early, in
        frames where it misfits (above ``bad_misfit``) and the best fits (below ``good_misfit``).
        The bank clips each frame's misfit to ``[good_misfit, bad_misfit]``: poses that both fit
        the mask well tie, and so do poses that both misfit it; a tie keeps the older track.
    check_every : int
        Frames between cold checks (0: never).
    check_ratio : float
        A cold-check basin is spawned when its cost is below this times the best track's.
    vel_damp : float
        Damping of each parameter's rate by how little its measurement weighs (the Kalman gain
        ``k``: the rate is scaled by ``1 - vel_damp (1 - k)``), so a rate is not carried along a
        direction the fit barely measures (see :class:`~poseflex_classic.flex.track.kalman.PoseTracker`).
    pick_every, pick_ratio : int, float
        Every ``pick_every`` frames (0: never) where the best track explains the mask, the fit's
        own cold pick replaces it (re-initialisation) when the pick is another pose whose misfit
        is below ``pick_ratio`` times the track's warm fit's. Chosen on random scenes 2000-2003
        (sequence seed 500, 150 frames, with ``vel_damp=0.5``): fit-good frames off by > 5 deg
        27 -> 11 of 279 (longest run 10 -> 6); ``vel_damp`` alone 20, the pick alone 17.
    pick_floor : bool
        Skip the pick (until a later frame) where it cannot take over: where ``pick_ratio`` times
        the track's misfit is at most the least misfit of any fit since the reset. Off by default
        (see the issue-19 notes for its figures).
    reacquire_pick : bool
        At a re-acquisition (the cold search beside a running track) lead with the fit's own cold
        pick (its dearest part); False: the tracker's own grid and short runs only.
    cold_starts, cold_finish : int
        Grid starts refined briefly, and distinct basins refined fully, by the cold search.
    gn_sigma_scale : float or array_like
        With the silhouette fit, the measurement sigma is its Gauss-Newton sigma times these
        factors per parameter (not the fit's own ``sigma_scale``, which is calibrated for single
        frames), then ``sigma_scale`` and the floor; tuned with the defaults above.
    report_sigma_scale, predicted_sigma_scale, fit_sigma_weight, fit_gap_weight : float
        The reported ``std`` (the filter itself is not changed): the filter's one-sigma times
        ``report_sigma_scale`` on a measured row and ``predicted_sigma_scale`` on a ``predicted``
        one; on a measured row added in quadrature, ``fit_sigma_weight`` times the frame's own
        fit sigma (the filter fuses frames whose errors are correlated, a bias or a wrong basin,
        so it is never surer than one frame; an unresolved parameter gets its range) and
        ``fit_gap_weight`` times the gap between the track and that fit (a track that departs
        from its measurement is unsure by the departure). Chosen on random scenes 1000-1007
        (sequence seed 900, 150 frames) for 68 % of errors within one sigma: 63.2 -> 68.1 %
        (measured rows 62.6 -> 67.6, predicted 64.9 -> 69.4), rows with an error above 10 deg
        that say ``ok`` with a sigma below a third of it 81 -> 35 of 193 (was 1.9, 0.7, 0, 0).
    segment_prior : bool
        A colour frame without a mask is segmented here, by one
        :class:`~poseflex_classic.flex.segment.ArmSegmenter` per sequence (its colour model carried
        from frame to frame); with ``segment_prior`` the best track's predicted pose, rendered, is
        its prior for the frame (issue 18: a soft prior, the image wins where clear), when that
        track explained the last mask (misfit below ``bad_misfit``). The fit then sees that mask.
        Off by default: on colour sequences (default scene and random scene 2004, sequence seed
        600, 90 frames) the prior moved the worst-parameter median 4.92 -> 4.82 deg on one and
        9.10 -> 12.60 on the other (a wrong track's render pulls the mask its way); the carried
        colour model alone: 5.14 -> 4.92 and 9.33 -> 9.10 against one ``segment_arm`` per frame.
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
        reacquire_after: int = 2,
        good_misfit: float = 0.02,
        bad_misfit: float = 0.04,
        good_gate_scale: float = 4.0,
        max_rms: float = 0.12,
        cold_after: int = 2,
        unresolved_sigma_deg: float = 30.0,
        max_hypotheses: int = 3,
        window: int = 8,
        margin: float = 3.0,
        check_every: int = 10,
        check_ratio: float = 0.8,
        cold_starts: int = 6,
        cold_finish: int = 3,
        gn_sigma_scale=GN_SIGMA_SCALE,
        report_sigma_scale: float = 1.3,
        predicted_sigma_scale: float = 0.8,
        fit_sigma_weight: float = 1.0,
        fit_gap_weight: float = 8.0,
        segment_prior: bool = False,
        vel_damp: float = 0.5,
        pick_every: int = 10,
        pick_ratio: float = 0.5,
        pick_floor: bool = False,
        reacquire_pick: bool = True,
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
        self.pick_every = int(pick_every)
        self.pick_ratio = float(pick_ratio)
        self.pick_floor = bool(pick_floor)
        self.reacquire_pick = bool(reacquire_pick)
        self._floor = np.inf  # the least misfit of any fit scored since the reset
        self.sigma_floor = np.radians(_per_param(sigma_floor_deg, self.d, "sigma_floor_deg"))
        self.cold_after = int(cold_after)
        self.unresolved_sigma = np.radians(float(unresolved_sigma_deg))
        self.check_every = int(check_every)
        self.check_ratio = float(check_ratio)
        self.cold_starts = int(cold_starts)
        self.cold_finish = int(cold_finish)
        if reacquire_after < 1:
            raise ValueError(f"reacquire_after must be >= 1, got {reacquire_after}")
        self.max_rejects = int(max_rejects)
        self.reacquire_after = int(reacquire_after)
        scales = scene_scales(scene)
        self.radius_px = scales.radius_px
        self.max_rms_px = float(max_rms) * self.radius_px  # 3.2 px on the default scene
        self.outline_px = 2.0 * scales.length_px + 2.0 * np.pi * scales.radius_px
        # a fit at its floor misfits by 0.1-0.2 px (the misfit's own render discretisation), a
        # 2 deg error in the first bend by about 0.02 radii: below that floor no radius is trusted
        self.good_misfit_px = max(float(good_misfit) * self.radius_px, _MISFIT_FLOOR_PX)
        self.bad_misfit_px = max(float(bad_misfit) * self.radius_px, 2 * _MISFIT_FLOOR_PX)
        self.good_gate_scale = float(good_gate_scale)
        self._disagree = 0  # consecutive gated, well-fitting measurements of the best track
        self._unfit = 0  # consecutive frames without a used, well-fitting measurement
        self._cold_wait = self.cold_after  # frames of those before the next cold search
        self._usable = False  # the best track's last measurement was usable
        self._obs = None  # the current frame's cleaned mask
        self.gn_sigma_scale = _per_param(gn_sigma_scale, self.d, "gn_sigma_scale")
        self.report_sigma_scale = float(report_sigma_scale)
        self.predicted_sigma_scale = float(predicted_sigma_scale)
        self.fit_sigma_weight = float(fit_sigma_weight)
        self.fit_gap_weight = float(fit_gap_weight)
        if fit is None:
            fit = SilhouetteFitEstimator(scene, **{"warm_accept_px": np.inf, **(fit_options or {})})
        if not isinstance(fit, FlexEstimator) and not callable(getattr(fit, "estimate", None)):
            raise TypeError(f"fit must be a flexible-arm estimator (with estimate(frame)), got {type(fit).__name__}")
        self.fit = fit
        # the silhouette fit's solver, composed step by step; any other estimator is called whole
        self.solver = fit.solver if isinstance(fit, SilhouetteFitEstimator) else None
        try:
            self._fit_takes_init = "init" in inspect.signature(fit.estimate).parameters
        except (TypeError, ValueError):
            self._fit_takes_init = False
        area = getattr(fit, "min_area_px", None)
        self.min_area_px = float(0.25 * scales.straight_radius_px**2 if area is None else area)
        self._obs_count = 0
        self.segment_prior = bool(segment_prior)
        self.segmenter = ArmSegmenter(scene)
        self.bank = BranchTracker(
            n,
            max_hypotheses=max_hypotheses if self.solver is not None else 1,
            window=window,
            # a lead of ``margin`` frames fitting badly where the best fits well
            margin=float(margin) * (self.bad_misfit_px - self.good_misfit_px),
            score_band=(self.good_misfit_px, self.bad_misfit_px),
            dt=1.0 / fps,
            accel_std=accel_std,
            gate_prob=gate_prob,
            vel_damp=vel_damp,
            max_rejects=2**31,  # re-initialisation is decided here, on the misfit (see the notes)
        )
        self.tracker = self.bank.template  # F, Q, d of the model (for smoothing and callers)
        self._last_check = 0

    def reset(self) -> None:
        """Forget the running track."""
        self.bank.reset()
        self._last_check = 0
        self._disagree = self._unfit = 0
        self._cold_wait = self.cold_after
        self._usable = False
        self._floor = np.inf
        self.segmenter.reset()

    # ------------------------------------------------------------------ measurement

    def as_measurement(self, r: FlexResult) -> Measurement:
        """A fit result as a :class:`Measurement` (unusable when failed or poor).

        An ``uncertain`` fit is a measurement: its sigma already spans what the mask allows.
        """
        if not r.has_pose or r.status == POOR_FIT:
            return Measurement(None, None, r.cost, r.status, r)
        if not r.extras.get("rms_px", 0.0) <= self.max_rms_px:  # NaN too
            return Measurement(None, None, r.cost, POOR_FIT, FlexResult(r.pose, POOR_FIT, r.cost, r.std, r.extras))
        std = np.full(self.d, np.nan) if r.std is None else np.asarray(r.std, dtype=float)
        # no sigma reported (another estimator, say): measured, but only loosely
        std = np.where(np.isnan(std), self.unresolved_sigma, std)
        s = np.minimum(np.maximum(self.sigma_scale * std, self.sigma_floor), self.unresolved_sigma)
        # a parameter the fit reports unresolved (infinite sigma, singular curvature: a distal bend
        # hidden whichever way it bends) is not measured: its solve only echoes the start, and an
        # echo counted as a measurement frame after frame would shrink the track's sigma with no
        # information
        s = np.where(np.isinf(std), _UNMEASURED_SIGMA, s)
        return Measurement(r.pose.as_array(), np.diag(s**2), r.cost, OK, r)

    def measure(self, frame: FlexFrame, init) -> tuple[np.ndarray | None, np.ndarray | None, FlexResult]:
        """The fit of ``frame`` warm-started at ``init`` (cold when None), as ``(z, R, fit_result)``."""
        if frame.error:
            return None, None, FlexResult.failed(frame.error)
        m = self.as_measurement(self._call_fit(frame, init))
        return m.z, m.R, m.result

    def _call_fit(self, frame, init) -> FlexResult:
        """The fit's estimate of ``frame``, warm-started at ``init`` where it takes a start."""
        try:
            # the fit divides by its active-point weight, which is 0 when nothing projects into the
            # image: a NaN RMS (caught later), not a warning
            with np.errstate(invalid="ignore", divide="ignore"):
                if init is not None and self._fit_takes_init:
                    return self.fit.estimate(frame, init=init)
                return self.fit.estimate(frame)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            return FlexResult.failed(solver_failed(str(exc)[:60] or type(exc).__name__))

    def _prior_mask(self) -> np.ndarray | None:
        """The best track's predicted pose rendered (the segmenter's prior), or None when no track
        explained the last mask."""
        best = self.bank.best
        if not self.segment_prior or best is None or not best.last_cost <= self.bad_misfit_px:  # NaN: none
            return None
        q = best.tracker.predict()[0][: self.d]
        with np.errstate(invalid="ignore", divide="ignore"):
            return render_mask_coarse(self.scene, canonical_array(q))

    def _masked(self, frame: FlexFrame) -> FlexFrame:
        """``frame`` with a mask: a colour frame without one is segmented here (``segment_prior``)."""
        if frame.error or frame.mask is not None or frame.image is None:
            return frame
        seg = self.segmenter(frame.image, prior=self._prior_mask())
        return FlexFrame(frame.name, mask=seg.mask, image=frame.image)

    def _prepare(self, frame: FlexFrame):
        """The frame's cleaned mask (``_obs``) and, with the silhouette fit, its distance image for
        warm solves; ``(sdf or None, status)``, ``_obs`` None when the frame has no usable mask
        (the one input check). ``frame`` has a mask (:meth:`_masked`) or none to be had."""
        self._obs = None  # the cleaned mask of this frame only
        mask = observed_mask(frame, self.scene.camera, segment=True, min_area_px=self.min_area_px, scene=self.scene)
        if isinstance(mask, FlexResult):
            return None, mask.status
        self._obs = clean_mask(mask)
        self._obs_count = int(np.count_nonzero(self._obs))
        return (self.solver.local_distance_image(self._obs) if self.solver is not None else None), OK

    def _solution(self, sol: FitSolution) -> Measurement:
        """A solution of the fit's solver as a measurement."""
        if not sol.ok:
            return Measurement(None, None, float("nan"), sol.status, FlexResult.failed(sol.status))
        with np.errstate(invalid="ignore", divide="ignore"):
            # the tracker's own factors on the Gauss-Newton sigma (the fit's are calibrated for
            # single frames; a track needs its errors' correlation from frame to frame)
            std = self.solver.sigma(sol) / self.solver.sigma_scale * self.gn_sigma_scale
        extras = {"rms_px": sol.rms_px, "iterations": sol.iterations, "active_points": sol.n_active}
        return self.as_measurement(FlexResult(sol.pose.canonical(), OK, float(sol.cost), std, extras))

    def misfit(self, q) -> float:
        """Mask misfit of pose ``q`` on the current frame: a mean outline offset (px); NaN without a mask.

        The pixels where the arm rendered at ``q`` and the observed mask disagree, per pixel of
        the arm's projected outline: the silhouette fit's ``pixel_misfit`` with that fit; with any
        other estimator :func:`~poseflex_classic.flex.sim.render.render_coverage_box` (one sample
        per pixel, 16-point rims one arm radius apart: the same response to a pose error within
        0.05 px per outline pixel on the tuning scenes). The render-box misfit in place of the
        fit's moved the lock statistics by a few frames either way (random scenes 2000-2003:
        23 -> 26 frames off of 273; default scene: 8 -> 9 of 186), so the fit's stays.
        """
        obs = self._obs
        if obs is None:
            return float("nan")
        if self.solver is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                return float(self.solver.pixel_misfit(np.asarray(q, dtype=float), obs)) / self.outline_px
        with np.errstate(invalid="ignore", divide="ignore"):
            small, (v0, v1, u0, u1) = render_coverage_box(
                self.scene, np.asarray(q, dtype=float), supersample=1, n_rim=16, step_mm=self.scene.arm.radius
            )
        n_obs = self._obs_count
        if small is None:
            return n_obs / self.outline_px
        inside = np.ascontiguousarray(obs[v0:v1, u0:u1]).view(np.uint8)
        diff = cv2.sumElems(cv2.absdiff(small, inside * np.uint8(255)))[0] / 255.0
        return (diff + float(n_obs - np.count_nonzero(inside))) / self.outline_px

    def _scored(self, m: Measurement) -> Measurement:
        """``m`` with its misfit, its covariance inflated when the misfit is above ``good_misfit``."""
        if m.z is None or self._obs is None:
            return m
        mf = self.misfit(m.z)
        if mf < self._floor:  # NaN: no
            self._floor = mf
        R = m.R
        if np.isfinite(mf) and mf > self.good_misfit_px:
            R = R * (mf / self.good_misfit_px) ** 2
        gate = self.good_gate_scale if mf <= self.good_misfit_px else 1.0  # NaN: the plain gate
        r = m.result
        if r is not None:
            r = FlexResult(r.pose, r.status, r.cost, r.std, {**r.extras, "misfit_px": mf})
        return Measurement(m.z, R, m.cost, m.reason, r, mf, gate)

    def _warm(self, q0, sdf) -> Measurement:
        try:
            with np.errstate(invalid="ignore", divide="ignore"):
                # with the fit's bend prior: a bend the mask does not show goes straight
                return self._scored(self._solution(self.solver.solve(np.asarray(q0, dtype=float), sdf, prior=True)))
        except (np.linalg.LinAlgError, ValueError, ArithmeticError, RuntimeError) as exc:
            reason = solver_failed(str(exc)[:50] or type(exc).__name__)
            return Measurement(None, None, float("nan"), reason, FlexResult.failed(reason))

    def _cold(self, frame, sdf, *, full: bool = True) -> list[Measurement]:
        """Distinct basins of the cold search, cheapest first, the fit's own pick leading.

        ``full=False`` (a re-acquisition, where the running track competes): without the
        skeleton's starts (the dearest part); the bank tells the basins apart on their misfit.
        """
        if self.solver is None:
            return [self._scored(self.as_measurement(self._call_fit(frame, None)))]
        solver = self.solver
        with np.errstate(invalid="ignore", divide="ignore"):
            starts = solver.grid_starts(sdf, self.cold_starts)
        if full:  # the skeleton's starts: the dearest part, only where no track competes
            starts = self.fit.skeleton_starts(frame) + starts
        with np.errstate(invalid="ignore", divide="ignore"):
            finished = solver.refine_distinct(solver.short_runs(starts, sdf), sdf, n=self.cold_finish)
        out = sorted((self._scored(self._solution(f)) for f in finished), key=lambda m: m.score)
        lead = self._fit_pick(frame) if full or self.reacquire_pick else None
        if lead is not None:  # the fit's own pick first, the other basins after it
            out = [lead] + [m for m in out if m.z is None or not poses_close(m.z, lead.z, 0.05)]
        return out or [Measurement(None, None, reason=solver_failed("no solution"))]

    def _fit_pick(self, frame) -> Measurement | None:
        """The silhouette fit's own cold pick (its basins told apart by their rendered masks).

        Run on the whole distance image, as the fit does; None without a mask.
        """
        if self._obs is None:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            m = self._solution(self.fit.cold_search(frame, self._obs))
        return self._scored(m) if m.z is not None else None

    def _check(self, sdf) -> Measurement | None:
        """A basin away from every track, cheaper than the best track by ``check_ratio``; or None."""
        best = self.bank.best
        last = best.fits[-1] if best is not None and best.fits else None
        if last is None or not np.isfinite(last.cost):
            return None
        avoid = [canonical_array(h.tracker.x[: self.d]) for h in self.bank.hyps]
        avoid += [_equivalent(a) for a in avoid]
        bar = self.check_ratio * last.cost
        with np.errstate(invalid="ignore", divide="ignore"):
            runs = self.solver.short_runs(self.solver.grid_starts(sdf, 2, avoid=avoid), sdf)
            runs = [r for r in runs if np.isfinite(r.cost) and r.cost < bar]
            if not runs:
                return None
            f = self.solver.refine(min(runs, key=lambda r: r.cost), sdf)
        m = self._solution(f)
        if m.z is None or not m.cost < bar:
            return None
        m = self._scored(m)  # kept only when it also explains the mask better than the best track
        return m if self.bank.clipped(m.misfit) < best.last_cost else None

    # ------------------------------------------------------------------ steps

    def _step(self, frame: FlexFrame) -> tuple[TrackStep, FlexResult]:
        bank = self.bank
        best = bank.best
        direct = self.solver is not None
        frame = self._masked(frame)  # the fit and the cold search see the mask segmented here
        sdf, reason = self._prepare(frame)
        if self._obs is None:
            self._usable = False
            m = Measurement(None, None, reason=reason, result=FlexResult.failed(reason))
            step = bank.step([m] * len(bank.hyps)) if bank.hyps else bank.skip(m)
            return step, m.result

        def warm(h) -> Measurement:  # the fit warm-started at h's prediction
            q_pred = h.tracker.predict()[0][: self.d]
            if direct:
                m = self._warm(q_pred, sdf)
            else:
                m = self._scored(self.as_measurement(self._call_fit(frame, PCCPose.from_array(q_pred))))
            if m.z is None and self._obs is not None:  # no measurement: the track pays its prediction's misfit
                m = Measurement(None, None, m.cost, m.reason, m.result, self.misfit(q_pred))
            return m

        tr = best.tracker if best is not None else None
        if tr is None:
            step = bank.start(self._cold(frame, sdf, full=True))
            self._after_cold(kept=False)
        else:
            ms = [warm(h) for h in bank.hyps]
            mb = ms[bank.hyps.index(best)]
            if mb.z is not None and not self._usable:  # evidence again after frames the fit could not explain
                self._cold_wait = self.cold_after
            self._usable = mb.z is not None
            # the best track's prediction still explains the mask: nothing to re-acquire
            fits_now = mb.z is not None and mb.misfit <= self.good_misfit_px
            if not fits_now and (self._unfit >= self._cold_wait or tr.rejects >= self.max_rejects):
                # a cold basin that does not explain the mask does not start a track beside a running one
                # (NaN: no misfit computed, another estimator's fit)
                cands = [m for m in self._cold(frame, sdf, full=False) if not m.misfit > self.bad_misfit_px]
                step = bank.start(cands, mb)
                self._after_cold(kept=bank.best is best)
            else:
                step = bank.step(ms)
                step = self._reacquire(ms, step)
                b = bank.best
                fits = b is not None and b.last_cost <= self.good_misfit_px  # the mask agrees: no check
                if direct and self.check_every and not fits and bank.k - self._last_check >= self.check_every:
                    self._last_check = bank.k
                    m = self._check(sdf)
                    if m is not None:
                        bank.spawn(m)
                        step = bank._prune()
                elif (
                    direct
                    and self.pick_every
                    and bank.k - self._last_check >= self.pick_every
                    and not self._unbeatable(b, ms)
                ):
                    self._last_check = bank.k
                    # the mask agrees, but with scores clipped at good_misfit a wrong basin that also
                    # fits ties with the right one: the fit's own cold pick takes over the best track
                    # when it explains the mask clearly better than the track's warm fit
                    mine = next((mi for h, mi in zip(bank.hyps, ms, strict=False) if h is b), None)
                    m = self._fit_pick(frame)
                    if (
                        m is not None
                        and mine is not None
                        and mine.z is not None
                        and not poses_close(m.z, mine.z, 0.05)
                        and m.misfit < self.pick_ratio * mine.misfit
                    ):
                        step = bank.reinitialise(b, m)
        b = bank.best
        fr = b.fits[-1] if b is not None else bank.pre_fits[-1]
        # ``is None``, not falsiness: an ``uncertain`` fit is a measurement, though not ``ok``
        return step, (FlexResult.failed(step.reason) if fr is None else fr)

    def _unbeatable(self, b, ms) -> bool:
        """With ``pick_floor``: no pick can take over, as it would have to explain the mask better
        than any fit of the sequence so far (``pick_ratio`` times the track's misfit at most the
        least seen); the pick then waits for a frame where the track misfits more."""
        if not self.pick_floor:
            return False
        mine = next((mi for h, mi in zip(self.bank.hyps, ms, strict=False) if h is b), None)
        return mine is not None and mine.z is not None and self.pick_ratio * mine.misfit <= self._floor

    def _after_cold(self, *, kept: bool) -> None:
        """Counters after a cold search: one that kept the running track waits twice as long for the next."""
        self._last_check = self.bank.k
        self._disagree = 0
        self._cold_wait = min(2 * self._cold_wait, 16 * self.cold_after) if kept else self.cold_after
        self._unfit = 0

    def _reacquire(self, ms: list[Measurement], step: TrackStep) -> TrackStep:
        """Count the best track's gated well-fitting measurements; re-initialise on enough in a row."""
        bank = self.bank
        b = bank.best
        if b is None:
            return step
        m = next((mi for h, mi in zip(bank.hyps, ms, strict=False) if h is b), None)
        good = m is not None and m.z is not None and m.misfit <= self.good_misfit_px  # NaN: not good
        if step.reason == "gated" and good:
            self._disagree += 1
            if self._disagree >= self.reacquire_after:
                self._disagree = 0
                step = bank.reinitialise(b, m)
        else:
            self._disagree = 0
        well = step.used and m is not None and not m.misfit > self.bad_misfit_px  # NaN: no misfit, well
        self._unfit = 0 if well else self._unfit + 1
        if well:
            self._cold_wait = self.cold_after
        return step

    def _safe_step(self, frame: FlexFrame) -> tuple[TrackStep, FlexResult]:
        """:meth:`_step`, or on any exception the frame without a measurement (module notes)."""
        snap = self.bank.snapshot()
        counters = (self._last_check, self._disagree, self._unfit, self._cold_wait, self._usable)
        colours = self.segmenter.model
        try:
            return self._step(frame)
        except Exception as exc:  # one frame's failure must not end the sequence
            self.bank.restore(snap)
            self.segmenter.model = colours
            self._last_check, self._disagree, self._unfit, self._cold_wait, self._usable = counters
            self._unfit += 1
            reason = solver_failed(f"{type(exc).__name__}: {exc}"[:60])
            m = Measurement(None, None, reason=reason, result=FlexResult.failed(reason))
            bank = self.bank
            step = bank.step([m] * len(bank.hyps)) if bank.hyps else bank.skip(m)
            return step, m.result

    def _result(self, step: TrackStep, fr: FlexResult, x=None, P=None) -> FlexResult:
        d = self.d
        x = step.x if x is None else x
        P = step.P if P is None else P
        extras = {"measurement": fr.status, "track": step.reason, "d2": step.d2}
        if "misfit_px" in fr.extras:
            extras["misfit_px"] = fr.extras["misfit_px"]
        if fr.pose is not None:
            extras["fit_pose"] = fr.pose
        if x is None and step.reason.startswith("solver:"):
            return FlexResult.failed(step.reason, **extras)  # the frame raised before any track
        if x is None:
            # no measurement yet (the sequence starts with lost frames): the filter's prior,
            # the straight arm with a one-sigma of the joint range, reported as predicted
            extras["track"] = "prior"
            return FlexResult(PCCPose.from_array(np.zeros(d)), "predicted", float("nan"), self._prior_std, extras)
        if not np.all(np.isfinite(x)):
            return FlexResult.failed(fr.status if fr.status != OK else solver_failed("no track"), **extras)
        pose = PCCPose.from_array(canonical_array(x[:d]))
        # never reported as more uncertain than the joint range (an unmeasured parameter's variance is huge)
        k = self.report_sigma_scale if step.used else self.predicted_sigma_scale
        var = k**2 * np.maximum(np.diag(P)[:d], 0.0)
        if step.used and fr.pose is not None and fr.std is not None:
            # the frame's own fit: the track is never surer than its measurement alone (the filter
            # fuses frames whose errors are correlated: a bias, a wrong basin, an unresolved bend),
            # and a track that departs from its measurement is unsure by that departure
            ms = np.asarray(fr.std, dtype=float)
            ms = np.where(np.isnan(ms), 0.0, np.minimum(ms, self._prior_std))  # inf (unresolved): the range
            za, _ = align_measurement(fr.pose.as_array(), np.asarray(x[:d], dtype=float))
            var = var + (self.fit_sigma_weight * ms) ** 2 + (self.fit_gap_weight * (za - x[:d])) ** 2
        std = np.minimum(np.sqrt(var), self._prior_std)
        extras["state"] = np.asarray(x).copy()
        if step.used:
            return FlexResult(pose, "ok", fr.cost, std, extras)
        return FlexResult(pose, "predicted", float("nan"), std, extras)

    def estimate(self, frame: FlexFrame) -> FlexResult:
        """One online step of the running track (see the class notes)."""
        step, fr = self._safe_step(frame)
        return self._result(step, fr)

    def safe_estimate(self, frame: FlexFrame) -> FlexResult:
        return self.estimate(frame)  # already safe: a frame that raises is a row (module notes)

    def estimate_sequence(self, frames: Iterable[FlexFrame]) -> Iterator[FlexResult]:
        """Track the frames in order (from a fresh track); smoothed at the end when ``smooth``."""
        self.reset()
        if not self.smooth:
            for frame in frames:
                yield self.estimate(frame)
            return
        for frame in frames:
            self._safe_step(frame)
        yield from self.smoothed()

    def smoothed(self) -> Iterator[FlexResult]:
        """The RTS-smoothed rows of the frames tracked since the last :meth:`reset` (offline).

        The surviving hypothesis's history, smoothed in stretches that restart at its
        (re-)initialisations (:func:`~poseflex_classic.flex.track.kalman.smooth_states`).
        """
        b = self.bank.best
        steps = b.steps if b is not None else self.bank.pre_steps
        fits = [
            FlexResult.failed(s.reason) if f is None else f
            for s, f in zip(steps, b.fits if b is not None else self.bank.pre_fits, strict=True)
        ]
        xs, Ps = smooth_states(steps, self.tracker.F, self.tracker.Q)
        for s, fr, x, P in zip(steps, fits, xs, Ps, strict=True):
            yield self._result(s, fr, x, P)
