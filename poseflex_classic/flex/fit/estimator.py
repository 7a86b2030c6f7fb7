"""Silhouette fit of the PCC arm (render-and-compare), with a calibrated one-sigma per parameter.

The pose ``q = (theta_1..theta_n, gamma, delta)`` (SPEC section 3) is fitted so that the tube, as
the camera would see it, lies on the observed mask's outline. The model side is the CasADi twin of
the kinematics and the distorting camera (:mod:`poseflex_classic.flex.fit.casadi_model`), compiled once per
scene with its Jacobian; the data side is the mask's signed distance image (outside > 0, inside
< 0, in pixels), looked up bilinearly per frame, so nothing is rebuilt per frame.

Residuals (pixels), for backbone samples ``i`` that project into the image:

- ``sdf(left_i)`` and ``sdf(right_i)``: both grazing edge points of the tube lie on the outline.
  Together they fix the projected half-width ``f r / Z`` and so depth and the distal bend, which a
  one-sided chamfer of the backbone leaves loose;
- ``sdf(centre_i) + half_i``: the backbone is inside the silhouette, a half-width deep;
- ``sdf(cap)``, weighted up: the tip's end disc reaches the end of the silhouette, so a shortened or
  folded arm (whose cap would sit inside the mask) fits worse than the true one.

The Huber cost of these is minimised by a bounded Levenberg-Marquardt (Gauss-Newton with
iteratively reweighted residuals) from several starts; the best is kept. The one-sigma of each
parameter comes from the Gauss-Newton curvature at the optimum, ``s^2 (J^T W J)^-1`` with ``s^2``
the weighted residual variance, times a factor per parameter (``sigma_scale``) for the
correlation of neighbouring boundary residuals and for the remaining model error, fitted on
boundary-noise masks from held-out seeds (``benchmarks/calibrate_sigma.py``).

Initialisation:

1. a warm start, ``estimate(frame, init=pose)`` or the attribute ``estimator.init`` (a tracker
   sets it to its prediction before each frame; it is not cleared by the estimator). If the warm
   fit is poor (RMS residual above ``warm_accept_px``) the cold path runs as well;
2. on the cold path, a coarse grid over roll and bends scored in one batched call; the best few
   distinct candidates are refined;
3. when the best of those fits worse than ``skip_skeleton_px`` (RMS), the skeleton estimator's
   pose and perturbations of its roll, when it is registered (``"skeleton" in
   available("flex")``). On clean masks the grid's fit is usually good already and the
   skeleton (about a third of a cold fit's time) is skipped; on occluded or noisy masks it runs
   and its starts compete. With ``grid_first=False`` the order is reversed (the skeleton's
   starts first, the grid skipped when they fit to ``skip_grid_px``): slower and, on the
   benchmark seeds, no more accurate;
4. from the best cold solution, the distal bends restart across their range (``rescan_bends``):
   along beta the cost has separate basins (S-shapes, parts hidden behind the root), and the
   grid's three beta values often start in the wrong one;
5. when the pick's rendered mask still misses more than ``escalate_misfit`` of the mask's area,
   ``n_escalate`` further grid starts (usually a roll a quarter turn from every first start).

Which model points lie on the outline is decided per solve (and again when the active set
changes): a backbone centre is hidden when it falls inside a capsule of another part of the
projected tube; an edge point or the tip cap when it lies more than ``cover_margin_px`` inside
the model's own silhouette at the current pose (the union of the convex hulls of consecutive
projected disc rims, tested without drawing it: about 0.15 ms). The capsule
test alone misses where the tube is foreshortened (a distal segment bending away from or toward
the camera runs inside the silhouette of nearer parts), and there the true pose costs more than
a wrong one. Points beyond the image's edge (up to half the distance image's padding, ``pad_px``) count one-sided too, so that a
tip leaving the image is not charged.

The outline cost leaves distinct basins of near-equal cost (the distal bend toward or away from
the camera moves the outline by a pixel or two); of the finished solutions within
``select_ratio`` of the best cost, the one whose rendered mask differs from the observed one in
the fewest pixels is kept (:meth:`SilhouetteSolver.pixel_misfit`).

The model, the solves and the cold search are :class:`~poseflex_classic.flex.fit.solver.SilhouetteSolver`
(built once per scene; its results are :class:`~poseflex_classic.flex.fit.solver.FitSolution`), which
a tracker composes directly; this module's estimator is the thin per-frame layer on top (input
checks, warm or cold, the skeleton's starts, the result). The residuals, the cover tests and the
Levenberg-Marquardt algebra run in compiled kernels (:mod:`poseflex_classic.flex.fit._kernel`,
numba) around CasADi's compiled model.

The data side is cleaned first (:func:`~poseflex_classic.flex.mask.clean_mask`): small blobs dropped, holes filled, and the
outermost pixels replicated from inside, since a mask that loses them (as the ``mask-noise``
warp does) would otherwise draw an outline along the image edge right through the arm's root.
``benchmarks/diag_fit_truth.py`` compares the cost at the true pose with the cost at the pose
picked, which separates model mismatches from missed basins.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ...estimators import available, get_flex
from ..base import FlexEstimator, FlexFrame, FlexResult, observed_mask, solver_failed
from ..mask import clean_mask
from ..model.arm import PCCPose
from .solver import FitSolution, SilhouetteSolver

__all__ = [
    "FitSolution",
    "SilhouetteFitEstimator",
    "SilhouetteSolver",
    "fit_result_arrays",
]


class SilhouetteFitEstimator(FlexEstimator):
    """Render-and-compare fit of the PCC pose to the mask (method ``fit``).

    Parameters
    ----------
    scene : Scene
    min_area_px : float, optional
        Masks with fewer pixels fail with ``no-arm`` (``empty-mask`` for none); None: a quarter
        of the square of the arm's projected radius (``solver.scales.straight_radius_px``; 149 px on
        the default scene).
    use_skeleton : bool
        Use the registered skeleton estimator for cold starts when there is one
        (:meth:`skeleton_starts`).
    init : PCCPose, optional
        Warm start for the next frames (a tracker may set ``estimator.init`` before each frame).
    warm_accept_px : float, optional
        A warm fit with an RMS residual above this also runs the cold path (None: a tenth of
        the projected radius).
    poor_fit_misfit, probe_sigma, spread_min : float
        The row's status (:meth:`~poseflex_classic.flex.fit.solver.SilhouetteSolver.judge`):
        ``poor-fit`` when the answer's rendered mask differs from the observed one in more than
        ``poor_fit_misfit`` times the mask's outline pixels; a parameter whose sigma exceeds
        ``probe_sigma`` (rad) is probed across its range, and one whose cost allows a range
        wider than ``spread_min`` (rad) makes the row ``uncertain`` with a sigma of at least
        that range's ``W / sqrt(12)``.
    rival_tol : float
        A rival solution of the cold search whose rendered mask misses the mask in at most
        ``1 + rival_tol`` times the answer's pixels makes the row ``uncertain``, with a sigma of
        at least half the difference in every parameter where they differ by more than
        ``spread_min`` (:meth:`~poseflex_classic.flex.fit.solver.SilhouetteSolver.judge`).

    A frame without a mask is segmented from its colour image
    (:func:`~poseflex_classic.flex.base.observed_mask` with ``segment=True``).
    **solver_options
        Every setting of :class:`~poseflex_classic.flex.fit.solver.SilhouetteSolver` (``n_samples``,
        ``huber_px``, ``sigma_scale``, ``bend_prior``, ...; listed and explained there). Any
        other name is an :class:`~poseflex_classic.flex.base.OptionError`.

    Attributes
    ----------
    solver : SilhouetteSolver
        The compiled model and its solver, built once here (a tracker composes its steps).
    """

    name = "fit"
    DEFAULTS: ClassVar[dict] = {
        **SilhouetteSolver.DEFAULTS,
        "min_area_px": None,
        "use_skeleton": True,
        "init": None,
        "warm_accept_px": None,
        "poor_fit_misfit": 1.0,
        "probe_sigma": 0.03,
        "spread_min": 0.15,
        "rival_tol": 0.08,
    }

    def __init__(self, scene, **options) -> None:
        super().__init__(scene, **options)
        o = self.options
        self.init = o["init"]
        #: the model and the solver (public: a tracker composes its steps)
        self.solver = SilhouetteSolver(scene, **{k: o[k] for k in SilhouetteSolver.DEFAULTS})
        r_px = self.solver.scales.straight_radius_px
        self.min_area_px = float(0.25 * r_px**2 if o["min_area_px"] is None else o["min_area_px"])
        self.warm_accept_px = float(0.1 * r_px if o["warm_accept_px"] is None else o["warm_accept_px"])
        self._judge = {k: float(o[k]) for k in ("poor_fit_misfit", "probe_sigma", "spread_min", "rival_tol")}
        self._skeleton = self._make_skeleton() if o["use_skeleton"] else None

    def _make_skeleton(self):
        """The registered skeleton estimator, for starts; None when there is none or it fails."""
        if "skeleton" not in available("flex"):
            return None
        try:
            return get_flex("skeleton")(self.scene)
        except Exception:  # an optional helper must not break the fit
            return None

    @property
    def model(self):
        """The solver's compiled :class:`~poseflex_classic.flex.fit.casadi_model.SilhouetteModel`."""
        return self.solver.model

    def skeleton_starts(self, frame: FlexFrame) -> list[np.ndarray]:
        """Starts from the skeleton estimator's pose of ``frame`` and two perturbations of its roll
        (none without a skeleton, or when it fails)."""
        if self._skeleton is None:
            return []
        try:
            r = self._skeleton.estimate(frame)
        except Exception:
            return []
        if not r.ok:
            return []
        q = r.pose.as_array()
        starts = [q]
        for dd in (-0.4, 0.4):
            p = q.copy()
            p[-1] += dd
            starts.append(p)
        return starts

    def cold_search(self, frame: FlexFrame, obs, *, sdf=None) -> FitSolution:
        """The solver's cold search on the cleaned mask ``obs`` of ``frame`` (``sdf`` its distance
        image, when known), with the skeleton's starts (:meth:`skeleton_starts`) as its extra
        starts."""
        return self.solver.cold_search(obs, extra_starts=lambda: self.skeleton_starts(frame), sdf=sdf)

    def estimate(self, frame: FlexFrame, init: PCCPose | None = None) -> FlexResult:
        """Fit the pose to ``frame.mask``; ``init`` (or ``self.init``) is a warm start."""
        mask = observed_mask(frame, self.scene.camera, segment=True, min_area_px=self.min_area_px, scene=self.scene)
        if isinstance(mask, FlexResult):
            return mask
        try:
            return self._estimate(frame, mask, init if init is not None else self.init)
        except (np.linalg.LinAlgError, RuntimeError, ValueError, FloatingPointError) as exc:
            return FlexResult.failed(solver_failed(str(exc) or type(exc).__name__))

    def _estimate(self, frame, mask, init) -> FlexResult:
        obs = clean_mask(mask)
        solver = self.solver
        if init is not None:
            # a warm start stays near the mask, where the cropped distance image is exact (and
            # the judgement's looks beyond the crop see distances of at least its margin)
            q0 = init.as_array() if isinstance(init, PCCPose) else np.asarray(init, dtype=float)
            sdf = solver.local_distance_image(obs)
            best = solver.solve(q0, sdf)
            tried = 1
            if best.rms_px > self.warm_accept_px:
                # the cold search scores poses far from the mask too: the whole distance image
                sdf_all = solver.distance_image(obs)
                cold = self.cold_search(frame, obs, sdf=sdf_all)
                tried += solver.n_starts
                if cold.cost < best.cost:
                    best, sdf = cold, sdf_all
        else:
            sdf = solver.distance_image(obs)
            best = self.cold_search(frame, obs, sdf=sdf)
            tried = solver.n_starts
        if not best.ok:
            return FlexResult.failed(best.status)
        best = solver.with_sigma(best)
        verdict = solver.judge(best, obs, sdf, **self._judge)
        extras = {
            "rms_px": best.rms_px,
            "iterations": best.iterations,
            "active_points": best.n_active,
            "starts": tried,
            "misfit_px": verdict.misfit_px,
            "misfit_tol_px": verdict.misfit_tol_px,
            "gn_std": best.sigma,
        }
        return FlexResult(best.pose.canonical(), verdict.status, best.cost, verdict.std, extras)


def fit_result_arrays(results, n_params):
    """Poses and sigmas of results as ``(N, n_params)`` arrays (NaN for failed frames)."""
    q = np.full((len(results), n_params), np.nan)
    s = np.full((len(results), n_params), np.nan)
    for i, r in enumerate(results):
        if r.has_pose:
            q[i] = r.pose.as_array()
            if r.std is not None:
                s[i] = r.std
    return q, s
