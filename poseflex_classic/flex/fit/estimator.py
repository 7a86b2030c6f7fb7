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
a wrong one. Points beyond the image's edge (up to ``_PAD / 2``) count one-sided too, so that a
tip leaving the image is not charged.

The outline cost leaves distinct basins of near-equal cost (the distal bend toward or away from
the camera moves the outline by a pixel or two); of the finished solutions within
``select_ratio`` of the best cost, the one whose rendered mask differs from the observed one in
the fewest pixels is kept (:meth:`SilhouetteFitEstimator.pixel_misfit`).

The residuals, the cover tests and the Levenberg-Marquardt algebra run in compiled kernels
(:mod:`poseflex_classic.flex.fit._kernel`, numba) around CasADi's compiled model.

The data side is cleaned first (:func:`clean_mask`): small blobs dropped, holes filled, and the
outermost pixels replicated from inside, since a mask that loses them (as the ``mask-noise``
warp does) would otherwise draw an outline along the image edge right through the arm's root.
``benchmarks/diag_fit_truth.py`` compares the cost at the true pose with the cost at the pose
picked, which separates model mismatches from missed basins.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ...estimators import available, get_flex
from ..base import FlexEstimator, FlexFrame, FlexResult
from ..mask import PAD_PX, _mask_box, clean_mask, mask_signed_distance, signed_distance_crop, smooth_distance
from ..model.arm import PCCPose
from ..sim.render import _NEAR_MM, render_coverage_box
from . import _kernel as _k
from .casadi_model import build_rim_model, build_silhouette_model

__all__ = [
    "SilhouetteFitEstimator",
    "fit_result_arrays",
]

_PAD = PAD_PX
_TWO_PI = 2.0 * math.pi
# The self-occlusion test counts a pixel as inside the model's silhouette within this distance of
# it: half a pixel (0.0, the exact silhouette, cost 10 points of beta Acc5 on G3 seed 100;
# 0.5 is what OpenCV's fill drew before the renderer took out its overfill).
_HULL_TOL_PX = 0.5


class SilhouetteFitEstimator(FlexEstimator):
    """Render-and-compare fit of the PCC pose to the mask (method ``fit``).

    Parameters
    ----------
    scene : Scene
    n_samples : int
        Backbone samples of the model (the symbolic model is built once, here).
    huber_px : float
        Huber threshold of the residuals (px).
    max_iter : int
        Levenberg-Marquardt iterations per start.
    n_starts : int
        Cold-start candidates refined (from the coarse grid, plus the skeleton's when present).
    n_finish : int
        Distinct candidates (best after the short runs) that are refined to convergence.
    min_area_px : int
        Masks with fewer pixels fail with ``tiny-mask`` (``empty-mask`` for none).
    sigma_scale : float or (n + 2,) array_like
        Factor on the Gauss-Newton one-sigma per parameter (see the module docstring). The
        default was fitted for the default scene's two-segment arm on boundary-noise masks from
        held-out seeds (``benchmarks/calibrate_sigma.py``: the 68th percentile of
        ``|error| / sigma``); for another number of segments its median is used.
    use_skeleton : bool
        Use the registered skeleton estimator for initialisation when there is one.
    init : PCCPose, optional
        Warm start for the next frames (a tracker may set ``estimator.init`` before each frame).
    warm_accept_px : float
        A warm fit with an RMS residual above this also runs the cold path.
    rescan_bends : tuple of float
        Values the distal bends restart from, around the best cold solution (empty: none).
    grid_first : bool
        Start the cold path from the coarse grid and run the skeleton only when that fits worse
        than ``skip_skeleton_px`` (the default); otherwise the skeleton's starts come first.
    skip_skeleton_px : float
        With ``grid_first``: the RMS residual (px) below which the skeleton is not run.
    skip_grid_px : float
        Without ``grid_first``: when the fit from the skeleton's starts has an RMS residual
        below this, the coarse grid of starts is skipped (0: never).
    exact_cover : bool
        Decide which edge points the model's own tube hides from the model's silhouette
        (:meth:`_covered_exact`) rather than from capsules around the backbone.
    select_ratio : float
        Distinct basins whose cost is within this factor of the lowest are told apart by their
        rendered masks (:meth:`pixel_misfit`).
    n_escalate, escalate_misfit : float
        When the cold pick's rendered mask differs from the observed one in more than
        ``escalate_misfit`` times the mask's area, ``n_escalate`` further grid starts are tried.
    sdf_smooth_px : float
        Gaussian blur (px) of the mask's distance image (:func:`smooth_distance`): without it a
        solve stops where the staircase of the mask's outline happens to stop it.
    bend_prior : float
        Weight (px^2 per rad^2 of cost) of a prior pulling the bends toward straight, in the cold
        search's final solve only (and in a tracker's warm solves). Where the mask does not show
        a distal bend (the segment hidden behind the proximal one for a wide range of bends; 8.7 %
        of clean G3 frames) every bend of that range fits equally, and the least one is returned
        instead of wherever the search's start left it. Where the bend is seen, the cost's own curvature in it is over 4 x 10^4
        times this on 99 % of frames (274 clean G3 frames; median 2 x 10^6), so the pull there
        is under 0.0015 degrees per radian of bend. (0.1 did the same on hidden bends but cost
        2 degrees of beta median on occluded masks, where the bend is seen only weakly.) 0 turns
        it off.
    step_tol, cost_rtol : float
        The solver stops when the largest parameter step (rad) falls below ``step_tol`` or a
        step lowers the cost by less than ``cost_rtol`` times the cost. Loose values (1e-3)
        save about 15 % of the residual evaluations on clean masks but lose accuracy on
        occluded ones, where steps are small and many.
    """

    name = "fit"

    def __init__(
        self,
        scene,
        *,
        n_samples: int = 32,
        huber_px: float = 1.5,
        max_iter: int = 25,
        n_starts: int = 4,
        n_finish: int = 2,
        min_area_px: int = 150,
        sigma_scale=(5.35, 5.55, 3.18, 3.92),
        use_skeleton: bool = True,
        init: PCCPose | None = None,
        warm_accept_px: float = 2.5,
        cover_margin_px: float = 1.0,
        centre_weight: float = 0.5,
        cap_weight: float = 3.0,
        rescan_bends: tuple = (-0.7, 0.7),
        skip_grid_px: float = 0.6,
        exact_cover: bool = True,
        select_ratio: float = 1.6,
        n_escalate: int = 8,
        escalate_misfit: float = 0.08,
        step_tol: float = 1e-4,
        cost_rtol: float = 0.0,
        grid_first: bool = True,
        skip_skeleton_px: float = 1.2,
        sdf_smooth_px: float = 0.7,
        bend_prior: float = 0.01,
    ) -> None:
        super().__init__(scene)
        if n_samples < 4:
            raise ValueError(f"n_samples must be >= 4, got {n_samples}")
        if huber_px <= 0:
            raise ValueError(f"huber_px must be > 0, got {huber_px}")
        self.huber_px = float(huber_px)
        self.max_iter = int(max_iter)
        self.n_starts = int(n_starts)
        self.n_finish = int(n_finish)
        self.min_area_px = int(min_area_px)
        scale = np.asarray(sigma_scale, dtype=float)
        if scale.ndim == 1 and scale.size != scene.arm.n_segments + 2:
            scale = np.full(scene.arm.n_segments + 2, float(np.median(scale)))
        self.sigma_scale = np.broadcast_to(scale, (scene.arm.n_segments + 2,)).copy()
        self.warm_accept_px = float(warm_accept_px)
        self.init = init
        self.cover_margin_px = float(cover_margin_px)
        self.rescan_bends = tuple(float(b) for b in rescan_bends)
        self.skip_grid_px = float(skip_grid_px)
        self.exact_cover = bool(exact_cover)
        self.select_ratio = float(select_ratio)
        self.n_escalate = int(n_escalate)
        self.escalate_misfit = float(escalate_misfit)
        self.step_tol = float(step_tol)
        self.cost_rtol = float(cost_rtol)
        self.grid_first = bool(grid_first)
        self.skip_skeleton_px = float(skip_skeleton_px)
        if sdf_smooth_px < 0:
            raise ValueError(f"sdf_smooth_px must be >= 0, got {sdf_smooth_px}")
        self.sdf_smooth_px = float(sdf_smooth_px)
        if bend_prior < 0:
            raise ValueError(f"bend_prior must be >= 0, got {bend_prior}")
        self.bend_prior = float(bend_prior)
        arm = scene.arm
        self.n = arm.n_segments
        self._grid = self._start_grid()
        self.model = build_silhouette_model(scene, n_samples=n_samples, n_batch=len(self._grid))
        M = self.model.n_samples
        self._w = np.concatenate([np.full(M, centre_weight), np.ones(2 * M), [cap_weight]])
        self.lower = np.array([-arm.bend_limit] * self.n + [-arm.yaw_limit, -np.inf])
        self.upper = np.array([arm.bend_limit] * self.n + [arm.yaw_limit, np.inf])
        self._skeleton = None
        if use_skeleton and "skeleton" in available("flex"):
            try:
                self._skeleton = get_flex("skeleton")(scene)
            except Exception:  # an optional helper must not break the fit
                self._skeleton = None
        # the backbone sample of each point (its neighbouring capsules do not hide it)
        own = np.concatenate([np.arange(M)] * 3 + [[M - 1]])
        a = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
        self._ring_u = np.cos(a) * (self.cover_margin_px + 1.0)
        self._ring_v = np.sin(a) * (self.cover_margin_px + 1.0)
        self._r2max = 0.95 * scene.camera.max_valid_radius() ** 2
        self._buffers = []
        self._evaluate = self._make_evaluator(self.model.silhouette)
        self._evaluate_batch = self._make_batch_evaluator()
        rims, self._n_disc = build_rim_model(scene, n_rim=16, step_mm=1.0)
        self._evaluate_rims = self._make_evaluator(rims)
        self._own = own.astype(np.int64)
        self._r2_rims = (0.98 * scene.camera.max_valid_radius()) ** 2
        self._nq = self.n + 2
        H, W = scene.camera.shape
        self._W, self._H = W, H

    # ------------------------------------------------------------------ set-up

    def _make_evaluator(self, fn):
        """Evaluate ``fn`` (one input, one output) through CasADi's zero-copy buffer, dense."""
        try:
            buf, ev = fn.buffer()
        except (AttributeError, RuntimeError, NotImplementedError):
            return lambda q: np.asarray(fn(q), dtype=float).ravel()
        q_in = np.zeros(fn.nnz_in(0))
        out = np.zeros(fn.nnz_out(0))
        buf.set_arg(0, memoryview(q_in))
        buf.set_res(0, memoryview(out))
        sp = fn.sparsity_out(0)
        rows = np.asarray(sp.row(), dtype=np.int64)
        size = sp.size1()
        self._buffers.append((buf, q_in, out))  # keep the memory the buffer points into alive

        def evaluate(q):
            q_in[:] = q
            ev()
            return _k.scatter(out, rows, size)

        return evaluate

    def _make_batch_evaluator(self):
        """``Q (B, n + 2) -> (uv (2 P, B), half (M, B))`` of the batched model, through its buffer.

        The arrays returned are overwritten by the next call.
        """
        fn = self.model.silhouette_batch
        B = self.model.n_batch
        try:
            buf, ev = fn.buffer()
            if not (fn.sparsity_out(0).is_dense() and fn.sparsity_out(1).is_dense()):
                raise NotImplementedError
        except (AttributeError, RuntimeError, NotImplementedError):
            return lambda Q: tuple(np.asarray(x, dtype=float) for x in fn(np.asarray(Q).T))
        q_in = np.zeros(fn.nnz_in(0))
        uv, half = np.zeros(fn.nnz_out(0)), np.zeros(fn.nnz_out(1))
        buf.set_arg(0, memoryview(q_in))
        buf.set_res(0, memoryview(uv))
        buf.set_res(1, memoryview(half))
        self._buffers.append((buf, q_in, uv, half))

        def evaluate(Q):
            q_in[:] = np.asarray(Q, dtype=float).ravel()  # (B, n + 2) row-major is (n + 2, B) column-major
            ev()
            return uv.reshape(B, -1).T, half.reshape(B, -1).T

        return evaluate

    def _start_grid(self) -> np.ndarray:
        n = self.n
        rolls = np.linspace(-np.pi, np.pi, 16, endpoint=False)
        b1 = (0.35, 0.85)
        b2 = (-0.6, 0.0, 0.6) if n > 1 else (None,)
        rows = []
        for d in rolls:
            for a in b1:
                for b in b2:
                    bends = [a] + ([b] * (n - 1) if b is not None else [])
                    rows.append([*bends, 0.0, d])
        return np.array(rows)

    # ------------------------------------------------------------------ residuals

    def _covered(self, x):
        """Points the model's own tube hides by the capsule test, from the packed output ``x``.

        A point is hidden when it falls inside a capsule of another part of the projected tube
        (radius: the half-width less ``cover_margin_px``; the capsules next to its own sample do
        not count).
        """
        M, P = self.model.n_samples, self.model.n_points
        u, v = x[0 : 2 * P : 2], x[1 : 2 * P : 2]
        cu, cv = u[:M].copy(), v[:M].copy()
        return _k.capsule_cover(u.copy(), v.copy(), self._own, cu, cv, self._half(x), self.cover_margin_px)

    def _half(self, x):
        P, M = self.model.n_points, self.model.n_samples
        o = 2 * P + 2 * P * self._nq
        return x[o : o + M].copy()

    def _covered_exact(self, q, x):
        """Points hidden by the model's own silhouette, without drawing it.

        The capsule test of :meth:`_covered` is kept for the backbone centres (whose residual
        needs the half-width along the axis). For the edge points and the tip cap it misses
        where the tube is foreshortened (the arm bending away from or toward the camera): the
        distal edge points then lie well inside the silhouette of nearer parts and must only be
        inside the mask. Here an edge point is hidden when every pixel centre on a ring of
        radius ``cover_margin_px + 1`` around it lies in the model's silhouette at the pose: the
        union of the convex hulls of consecutive disc rims (1 mm apart, 16 points each, the
        pieces :func:`poseflex_classic.flex.sim.render.render_mask_coarse` fills), tested in
        :func:`poseflex_classic.flex.fit._kernel.hull_cover` (about 0.15 ms with the rims), grown by
        ``_HULL_TOL_PX``. It agrees with the ring test on that mask rendered with the same growth
        for 99.9 % of the points of random poses.
        """
        return _k.exact_cover(
            x,
            self._evaluate_rims(q),
            self.model.n_points,
            self.model.n_samples,
            self._nq,
            self._own,
            self._n_disc,
            self.cover_margin_px,
            self._ring_u,
            self._ring_v,
            self._W,
            self._H,
            _HULL_TOL_PX,
            _NEAR_MM,
            self._r2_rims,
        )

    def _residuals(self, q, sdf, covered=None, x=None):
        """Residuals, Jacobian, active flags, the covered flags used and the model's output ``x``
        at ``q`` (evaluated unless given)."""
        if x is None:
            x = self._evaluate(q)
        if covered is None:
            covered = self._covered_exact(q, x) if self.exact_cover else self._covered(x)
        res, J, act = _k.residuals(
            x, self._nq, self.model.n_samples, sdf, covered, self._W, self._H, float(_PAD), self._r2max
        )
        return res, J, act, covered, x

    def _cost(self, res, act):
        """Huber cost over the active points, plus a fixed charge per inactive point."""
        return _k.huber_cost(res, act, self._w, self.huber_px)

    def _score_batch(self, Q, sdf):
        B = self.model.n_batch
        costs = np.empty(len(Q))
        for k in range(0, len(Q), B):
            chunk = Q[k : k + B]
            m = len(chunk)
            if m < B:
                chunk = np.vstack([chunk, np.repeat(chunk[-1:], B - m, axis=0)])
            uvf, half = self._evaluate_batch(chunk)
            cost = _k.batch_costs(
                uvf, half, sdf, self._w, self.huber_px, self._W, self._H, float(_PAD), self.cover_margin_px
            )
            costs[k : k + m] = cost[:m]
        return costs

    # ------------------------------------------------------------------ solver

    def _prior(self, q):
        """The bends' prior term toward straight: its cost and gradient (bends only)."""
        d = q[: self.n]
        return 0.5 * self.bend_prior * float(d @ d), self.bend_prior * d

    def _solve(self, q0, sdf, max_iter=None, prior=False):
        """Bounded Levenberg-Marquardt on the Huber cost; returns (q, cost, res, J, act, iters).

        With ``prior`` (and ``bend_prior > 0``), the cost includes the bends' prior
        ``bend_prior / 2 |bends|^2`` (rad): a bend the mask does not show then goes straight
        instead of staying where the solve started. ``res`` and ``J`` are the data's alone.
        """
        max_iter = self.max_iter if max_iter is None else max_iter
        c = self.huber_px
        w = self._w
        prior = prior and self.bend_prior > 0
        n = self.n
        q = np.clip(np.asarray(q0, dtype=float), self.lower, self.upper)
        res, J, act, cov, x = self._residuals(q, sdf)
        pc, pg = self._prior(q) if prior else (0.0, None)
        cost = self._cost(res, act) + pc
        lam = 1e-2
        it = 0
        for _outer in range(3):
            for _ in range(max_iter):
                it += 1
                A, g = _k.normal_equations(J, res, act, w, c)
                if prior:
                    A[range(n), range(n)] += self.bend_prior
                    g[:n] += pg
                improved = False
                for _try in range(6):
                    try:
                        q_new = _k.damped_step(A, g, lam, q, self.lower, self.upper)
                    except np.linalg.LinAlgError:
                        lam *= 10
                        continue
                    res_n, J_n, _, _, x_n = self._residuals(q_new, sdf, cov)
                    pc_n, pg_n = self._prior(q_new) if prior else (0.0, None)
                    cost_n = self._cost(res_n, act) + pc_n
                    if cost_n < cost:
                        step = float(np.abs(q_new - q).max())
                        gain = cost - cost_n
                        q, res, J, cost, pg, x = q_new, res_n, J_n, cost_n, pg_n, x_n
                        lam = max(lam / 3, 1e-6)
                        improved = True
                        break
                    lam *= 4
                if not improved or step < self.step_tol or gain < self.cost_rtol * cost:
                    break
            # re-gate: the set of points in the image may change with the pose
            res_g, J_g, act_new, cov_new, _ = self._residuals(q, sdf, x=x)
            if np.array_equal(act_new, act) and np.array_equal(cov_new, cov):
                break
            res, J, act, cov = res_g, J_g, act_new, cov_new
            pc, pg = self._prior(q) if prior else (0.0, None)
            cost = self._cost(res, act) + pc
        return q, cost, res, J, act, it

    # ------------------------------------------------------------------ public

    def _skeleton_starts(self, frame):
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

    def estimate(self, frame: FlexFrame, init: PCCPose | None = None) -> FlexResult:
        """Fit the pose to ``frame.mask``; ``init`` (or ``self.init``) is a warm start."""
        if frame.error:
            return FlexResult.failed(frame.error)
        if frame.mask is None:
            return FlexResult.failed("no-mask")
        mask = np.asarray(frame.mask, dtype=bool)
        if mask.shape != self.scene.camera.shape:
            return FlexResult.failed(f"mask-shape {mask.shape[1]}x{mask.shape[0]}")
        area = int(mask.sum())
        if area == 0:
            return FlexResult.failed("empty-mask")
        if area < self.min_area_px:
            return FlexResult.failed("tiny-mask")
        try:
            return self._estimate(frame, mask, init if init is not None else self.init)
        except (np.linalg.LinAlgError, RuntimeError, ValueError, FloatingPointError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return FlexResult.failed(f"solver-failed: {reason}"[:80])

    def _estimate(self, frame, mask, init):
        obs = clean_mask(mask)
        best = None
        tried = 0
        if init is not None:
            # a warm start stays near the mask, where the cropped distance image is exact
            q0 = init.as_array() if isinstance(init, PCCPose) else np.asarray(init, dtype=float)
            best = self._solve(q0, signed_distance_crop(obs, pad=_PAD, smooth_px=self.sdf_smooth_px))
            tried += 1
            if self._rms(best) > self.warm_accept_px:
                # the cold search scores poses far from the mask too: the whole distance image
                best_cold = self._cold_search(frame, obs)
                tried += self.n_starts
                if best_cold[1] < best[1]:
                    best = best_cold
        else:
            best = self._cold_search(frame, obs)
            tried += self.n_starts
        q, cost, res, J, act, iters = best
        if not np.all(np.isfinite(q)) or not np.isfinite(cost):
            return FlexResult.failed("solver-failed: non-finite")
        std = self._sigma(res, J, act)
        pose = PCCPose.from_array(q)
        canon = pose.canonical()
        extras = {
            "rms_px": self._rms(best),
            "iterations": iters,
            "active_points": int(act.sum()),
            "starts": tried,
        }
        return FlexResult(canon, "ok", cost, std, extras)

    def _cold_search(self, frame, obs):
        """The cold search on the mask's distance image, its pick polished on the smoothed one.

        The search (grid, skeleton, rescans, escalation) was tuned on the unsmoothed image, and
        smoothing changes which basins its short runs reach; the final solve from its pick on
        the smoothed image (:func:`smooth_distance`, the mask's box grown by ``_PAD``) takes the
        pose to the bottom of its valley. That solve also carries the bends' prior
        (``bend_prior``); with neither smoothing nor prior the pick is returned as it is.
        """
        sdf = mask_signed_distance(obs)
        pick = self._cold(frame, sdf, obs)
        found = _mask_box(obs, 0)
        if found is None or (self.sdf_smooth_px <= 0 and self.bend_prior <= 0):
            return pick
        _, (r0, r1, c0, c1) = found
        box = (r0, r1 + 1 + 2 * _PAD, c0, c1 + 1 + 2 * _PAD)  # in the padded image
        fin = self._solve(pick[0], smooth_distance(sdf, self.sdf_smooth_px, box), prior=True)
        return fin if np.isfinite(fin[1]) else pick

    def _cold(self, frame, sdf, obs=None):
        """Best solution from the coarse grid, the skeleton's starts and the bend rescan.

        ``obs`` is the cleaned observed mask (``frame.mask`` cleaned when not given): the
        distinct basins whose outline costs are close are told apart by their rendered masks.
        When the pick's rendered mask still misses more than ``escalate_misfit`` of the mask's
        area (every start fell into a wrong basin, usually a roll a quarter turn off), the next
        ``n_escalate`` grid starts are tried as well.
        """
        if obs is None:
            obs = clean_mask(np.asarray(frame.mask, dtype=bool))
        starts = None
        if self.grid_first:
            # the grid's starts first: when their best fits well, the skeleton is not needed
            starts = self._grid_picks(sdf, self.n_starts + self.n_escalate)
            finished = self._finish([self._solve(s, sdf, max_iter=6) for s in starts[: self.n_starts]], sdf)
            if self._rms(min(finished, key=lambda r: r[1])) >= self.skip_skeleton_px:
                sk_runs = [self._solve(s, sdf, max_iter=6) for s in self._skeleton_starts(frame)]
                finished += self._finish(sk_runs, sdf)
        else:
            # the skeleton's starts first: when their best fits well, the grid is not needed
            sk_runs = [self._solve(s, sdf, max_iter=6) for s in self._skeleton_starts(frame)]
            finished = []
            if sk_runs:
                r = min(sk_runs, key=lambda r: r[1])
                fin = self._solve(r[0], sdf)
                fin = fin if fin[1] <= r[1] else r
                if self._rms(fin) < self.skip_grid_px:
                    finished = [fin]
            if not finished:
                starts = self._grid_picks(sdf, self.n_starts + self.n_escalate)
                finished = self._finish(
                    sk_runs + [self._solve(s, sdf, max_iter=6) for s in starts[: self.n_starts]], sdf
                )
        best = min(finished, key=lambda r: r[1])
        pick, misfit = self._select(finished + self._rescan_bends(best, sdf), obs)
        if self.n_escalate <= 0:
            return pick
        if misfit is None:
            misfit = self.pixel_misfit(pick[0], obs)
        if misfit <= self.escalate_misfit * obs.sum():
            return pick
        if starts is None:
            starts = self._grid_picks(sdf, self.n_starts + self.n_escalate)
            more = starts
        else:
            more = starts[self.n_starts :]
        runs = [self._solve(s, sdf, max_iter=6) for s in more]
        extra = self._finish([r for r in runs if not _close(r[0], pick[0], 0.05)], sdf)
        if not extra:
            return pick
        best = min(extra, key=lambda r: r[1])
        return self._select([pick, *extra, *self._rescan_bends(best, sdf)], obs)[0]

    def _grid_picks(self, sdf, k):
        """The ``k`` best distinct poses of the coarse grid, best first."""
        costs = self._score_batch(self._grid, sdf)
        picked = []
        for j in np.argsort(costs):
            g = self._grid[j]
            if any(_close(g, p) for p in picked):
                continue
            picked.append(g)
            if len(picked) >= k:
                break
        return picked

    def _finish(self, runs, sdf):
        """The ``n_finish`` best distinct short runs, each refined fully.

        All are compared by the same cost afterwards: a start that is best after a short run
        can stall in a flat valley short of the minimum.
        """
        finished = []
        for r in sorted(runs, key=lambda r: r[1]):
            if any(_close(r[0], f[0], 0.05) for f in finished):
                continue
            fin = self._solve(r[0], sdf)
            finished.append(fin if fin[1] <= r[1] else r)
            if len(finished) >= self.n_finish:
                break
        return finished

    def _rescan_bends(self, best, sdf):
        """Solutions with the distal bends restarted from a few values across their range.

        Along a distal bend the cost has separate basins (the bend toward or away from the
        camera, and folds where part of the arm hides behind the root): from the best
        solution, short runs start at ``rescan_bends`` (and at the bend's negative), the rest
        kept; the ``n_finish`` best distinct ones whose cost is within ``select_ratio`` of the
        best are finished and returned (see :meth:`_select`).
        """
        if self.n < 2 or not self.rescan_bends:
            return []
        runs = []
        for j in range(1, self.n):
            for b0 in (*self.rescan_bends, -best[0][j]):
                if abs(b0 - best[0][j]) < 0.2:
                    continue
                q = best[0].copy()
                q[j] = b0
                runs.append(self._solve(q, sdf, max_iter=6))
        runs.sort(key=lambda r: r[1])
        out = []
        for r in runs:
            if r[1] > self.select_ratio * best[1] or len(out) >= self.n_finish:
                break
            if _close(r[0], best[0], 0.05) or any(_close(r[0], f[0], 0.05) for f in out):
                continue
            fin = self._solve(r[0], sdf)
            out.append(fin if fin[1] <= r[1] else r)
        return out

    def pixel_misfit(self, q, obs) -> float:
        """Pixels where the mask rendered at ``q`` and the observed mask ``obs`` disagree.

        The coverage is rendered at 2x sampling with 24-point rims on 0.5 mm discs (about 2 ms;
        a coarser discretisation than :mod:`poseflex_classic.flex.sim.simulate` uses, so simulated data
        does not compare against its own renderer), and ``sum |coverage - obs|`` is returned,
        summed exactly on the rendered arm's box (in 1/255 steps) plus the observed pixels
        outside it.
        """
        obs = np.asarray(obs, dtype=bool)
        small, (v0, v1, u0, u1) = render_coverage_box(self.scene, q, supersample=2, n_rim=24, step_mm=0.5)
        if small is None:
            return float(np.count_nonzero(obs))
        inside = np.ascontiguousarray(obs[v0:v1, u0:u1]).view(np.uint8)
        diff = cv2.sumElems(cv2.absdiff(small, inside * np.uint8(255)))[0]
        return diff / 255.0 + float(np.count_nonzero(obs) - np.count_nonzero(inside))

    def _select(self, cands, obs):
        """The candidate whose rendered mask matches ``obs`` best, among those whose outline cost
        is within ``select_ratio`` of the lowest, and its misfit (None when there was no choice).

        The outline residuals leave distinct basins with near-equal costs (a distal bend toward
        or away from the camera changes the outline by a pixel or two); the rendered mask tells
        them apart, since it also counts the area the outline points do not sample.
        """
        c0 = min(c[1] for c in cands)
        near = [c for c in cands if c[1] <= self.select_ratio * c0]
        distinct = []
        for c in sorted(near, key=lambda r: r[1]):
            if not any(_close(c[0], d[0], 0.02) for d in distinct):
                distinct.append(c)
        if len(distinct) == 1 or obs is None:
            return distinct[0], None
        scores = [self.pixel_misfit(c[0], obs) for c in distinct]
        k = int(np.argmin(scores))
        return distinct[k], scores[k]

    def _rms(self, sol):
        _, _, res, _, act, _ = sol
        n = max(act.sum(), 1.0)
        return float(
            np.sqrt(np.sum(act * self._w * res**2) / np.sum(act * self._w) if n else np.inf)
        )

    def _sigma(self, res, J, act):
        """One-sigma per parameter from the Gauss-Newton curvature at the solution.

        A parameter the residuals do not constrain (a distal bend whose segment is hidden
        whichever way it bends: its Jacobian column is zero) gets ``inf``; the others come from
        the curvature on the directions that are constrained, so they stay finite.
        """
        c = self.huber_px
        a = np.abs(res)
        wr = self._w * act * np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
        A = (J * wr[:, None]).T @ J
        dof = max(act.sum() - len(J[0]), 1.0)
        s2 = float(np.sum(wr * res**2) / dof)
        if not np.all(np.isfinite(A)):
            return np.full(J.shape[1], np.inf)
        lam, V = np.linalg.eigh(A)
        seen = lam > 1e-9 * max(lam[-1], 1e-300)
        d = s2 * np.einsum("ij,j,ij->i", V[:, seen], 1.0 / lam[seen], V[:, seen])
        loose = np.any(np.abs(V[:, ~seen]) > 0.1, axis=1)  # a share in an unconstrained direction
        d[loose] = np.inf
        return self.sigma_scale * np.sqrt(np.where(d > 0, d, np.inf))


def _close(a, b, tol=0.5):
    """Whether poses ``a`` and ``b`` differ by less than ``tol`` in every parameter (the roll,
    last, wrapped as :func:`poseflex_classic.flex.model.arm.wrap_angle` does). In plain Python: it runs
    thousands of times per frame on four numbers."""
    a, b = a.tolist(), b.tolist()
    for x, y in zip(a[:-1], b[:-1], strict=True):
        if not abs(x - y) < tol:
            return False
    return abs(math.pi - (math.pi - (a[-1] - b[-1])) % _TWO_PI) < tol


def fit_result_arrays(results, n_params):
    """Poses and sigmas of results as ``(N, n_params)`` arrays (NaN for failed frames)."""
    q = np.full((len(results), n_params), np.nan)
    s = np.full((len(results), n_params), np.nan)
    for i, r in enumerate(results):
        if r.ok:
            q[i] = r.pose.as_array()
            if r.std is not None:
                s[i] = r.std
    return q, s
