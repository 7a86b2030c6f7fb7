"""The skeleton estimator: mask -> skeleton -> robust Bezier -> 3D -> PCC angles.

This is the flexible-arm paper's classical baseline (SKL), built without its learned depth
network. Each step is its own module:

1. **Mask** (:mod:`poseflex_classic.flex.mask`). The given mask (or, for a colour-only frame,
   :func:`poseflex_classic.flex.segment.segment_arm`) is cleaned to the connected component
   that enters from the image border, holes filled (``clean_mask(keep="border-component")``).
2. **Skeleton** (:mod:`.graph`): thinning, the pixel graph and its main path, root to tip.
3. **Robust Bezier** (:mod:`.bezier`): a quintic Bezier fitted to the path by Huber least
   squares with refined chord-length parameters.
4. **Lifting** (:mod:`.lift`, a starting pose only): depth from the silhouette's width and a
   closed-form PCC pose.
5. **Tube fit** (:mod:`.tube`): the PCC pose fitted to the mask's outline with the known
   geometry, from the closed-form pose (alone first: where that fit is already at the noise
   level the grid is skipped), a coarse grid, and restarts of the weakly observed distal bend.
   Frames where the mask is one blob (the arm curled toward the camera) are fitted the same way.
6. **Judgement** (:mod:`.judge`): the values of each parameter the mask allows widen its sigma,
   the answer's render against the mask gives ``poor-fit``; the status follows (SPEC section 5).

Every pixel threshold is a multiple of the scene's own scales (:mod:`poseflex_classic.flex.model.scales`), the grid spans
the arm's joint limits.
"""

from __future__ import annotations

from typing import ClassVar

import cv2
import numpy as np
from skimage.morphology import skeletonize

from ...camera import invert_transform, transform_points
from ..base import (
    EMPTY_MASK,
    NO_ARM,
    OK,
    POOR_FIT,
    UNCERTAIN,
    FlexEstimator,
    FlexFrame,
    FlexResult,
    observed_mask,
    solver_failed,
)
from ..mask import clean_mask, touches_border
from ..model.arm import PCCPose, arm_frames, canonical_array
from ..model.scales import scene_scales
from .bezier import BezierFit, fit_bezier
from .chain import ChainSearch
from .graph import SkeletonPath, arc_length_px, skeleton_path
from .judge import RenderCheck, allowed_widths, boundary_length_px, render_split
from .lift import initial_pose, lift_curve, silhouette_contour
from .tube import TubeFit, edge_field, fit_pcc_to_mask, grid_poses, grid_starts, lookup, mask_residuals, project

__all__ = ["SkeletonEstimator"]

#: Backbone samples reported in ``extras["backbone_cam"]``.
N_BACKBONE = 37


class SkeletonEstimator(FlexEstimator):
    """The skeleton (SKL) baseline: mask -> skeleton -> robust Bezier -> 3D -> PCC angles.

    Parameters
    ----------
    scene : Scene
    degree : int
        Degree of the Bezier curve (default 5).
    n_samples : int
        Points sampled on the curve for lifting (default 40).
    refine : bool
        Refine the closed-form pose by the tube fit (default True).
    min_length_px : float, optional
        Shorter skeleton paths make a stub (see the statuses) (default None: 0.6 of the scene's
        projected tube radius, :mod:`poseflex_classic.flex.model.scales`; 15.9 px on the default scene).

    Every pixel scale comes from the scene (SPEC section 5; an option left at None is measured
    once at construction by :func:`~poseflex_classic.flex.model.scales.scene_scales`): ``min_piece_px`` [None: (0.75
    radius_px)^2, the area of an arm piece cut off by an occluder that joins the outline],
    ``max_pixels`` [None: a tenth of the image's pixels, the thinning budget], the thinning's
    down-sampling ``thin_radius_px`` [None, off: the largest integer factor that leaves the
    projected radius at least this many pixels; 7 cost the default scene's G3 beta median 0.78 ->
    1.69 deg and two occluded frames, though it was neutral on random scenes 1000-1011], the tip search
    [the image diagonal]; ``grid_shape`` [None: enough points for spacings ``grid_step``
    (0.25, 0.4, 0.25) rad of the first bend, later bends and yaw over the arm's joint limits
    ``bend_limit``, ``yaw_limit``, and 12 rolls], of which only the poses whose backbone lands
    on the mask's extent are scored.

    Statuses (SPEC section 5), judged on the answer (:mod:`.judge`): every parameter is swept
    over its joint range (step ``scan_step`` [2.5 deg]) and the run of values around the fit
    whose tube cost stays within ``scan_tol`` [4.0] of the fit's is what the mask allows, of
    span ``W``; each sigma is at least ``W / sqrt(12)``. The render check counts the two ways
    the pose's render and the mask differ apart, per pixel of the mask's outline: mask pixels
    outside the render (only the arm makes mask pixels: evidence against the pose; boundary
    noise gives up to about one per outline pixel) and render pixels off the mask (an occluder
    may hide them). ``poor-fit`` (with its pose): more than ``excess_px`` [1.25] of the first, or
    more than ``missing_px`` [40] of the second; where the second exceeds ``missing_ok_px``
    [5.0] plus ``noise_ratio`` [1.5] times the first (more than the boundary noise explains),
    or the fitted distal end lies more than ``partial_px`` [3.0] off the mask, the distal bend
    is a guess: its sigma is at least its range over sqrt(12). ``uncertain`` (with its pose): a
    sigma exceeds ``max_bend_std`` [3 deg; applied to every parameter]; ``ok``: neither.
    On a clean mask (its outline's roughness, the pixels a 3x3 median flips per outline pixel,
    below ``rough_clean`` [0.006]) the limits are ``clean_excess_px`` [0.75] and
    ``clean_missing_ok_px`` [0.5], and both counts together beyond ``clean_misfit_px`` [0.45] on
    a whole clean mask are ``poor-fit``. Thresholds calibrated on random scenes 1000-1007 with clean,
    ``mask-noise:0.5`` and ``occlusion:0.5`` masks: the true pose's first count stayed below
    1.15, its second below 32 (occluded) and 0.25 (clean); roughness 0.000-0.004 clean,
    0.014-0.06 noisy, 0.007-0.07 occluded. Without a pose: ``bad-frame: <name>: <problem>`` (no mask nor image, or a
    mask of the wrong size), ``empty-mask``, ``no-arm`` (skeleton shorter than
    ``min_length_px`` and the mask smaller than ``min_piece_px``; a larger mask with no skeleton
    to speak of is a stub of the arm, mostly out of view: a line through its deepest point
    stands in for the curve, the chain search scores depth only, and every sigma spans its
    joint range, ``extras["stub"]``); with ``refine=False`` also ``solver: no-depth`` (fewer than four axis
    points with an untruncated width on both sides, so no closed-form pose).

    Global search (``search`` ["chain"]): :class:`.chain.ChainSearch`, a beam search along the
    arm's chain over the joint limits (``chain_step`` [0.1 rad] for the first bend, yaw and
    roll, ``chain_bend_step`` [0.2] for later bends, ``chain_beam`` [None: 100 per bend after
    the first] partial chains kept, image samples outside the view cost ``chain_out`` [2] radii
    after the chain entered the view and ``chain_pre`` [2] before), scored against the mask's
    skeleton curve and depth; its ``n_grid`` best start the tube fit. On a damaged mask (rough
    outline, or pieces cut off by an occluder) the curve's far end is no tip, the search keeps
    ``n_damaged`` [8] starts and the ``grid_damaged`` [5] best poses of the tube-cost grid join
    them; ``search="grid"`` uses that grid alone (the search before issue 17's chain search).
    Other fitted starts whose render fits the mask within ``alt_tol`` [0.1 px per outline pixel]
    of the answer's widen each sigma to their distance over sqrt(3). ``compiled_render`` [True]:
    the render check without drawing the pose (:class:`.judge.RenderCheck`).

    Fit options (defaults in brackets): ``n_grid`` starts of the global search kept [5], ``max_iter`` [12],
    ``n_model`` backbone samples [37], ``hops`` restarts of each bend after the first [(0.4, 0.8)],
    ``coarse_scale`` [4.0], ``smooth_px`` median filter of the mask [0, off], ``early_cost``
    [25: the closed-form start is fitted alone first and the grid is skipped when that fit's
    cost is at most this, about 0.3 px RMS over the ~150 live edge residuals, the mask's
    quantisation on the default scene; 0 fits every start together], ``early_render`` [0.25: the
    search is also skipped when that fit's render misfit on a clean, whole mask is at most this
    per outline pixel, within what right poses reach on clean masks of random scenes; None: off], ``xtol`` [1e-5 rad, LM step that counts as
    converged], ``hop_iter`` and ``hop_coarse_iter`` [as ``max_iter`` and ``coarse_iter``] for
    the bend restarts. Every start is iterated to the end (``pick_by_render`` [True])
    and, among them and between the closed-form, grid and hop fits, the one whose render fits
    the mask best is kept: the mask pixels it leaves out plus ``missing_weight`` [0.5; 1 on a
    clean mask] times its pixels off the mask (a tube cost is blind to a pose that leaves the
    view).

    Notes
    -----
    ``extras`` of a fitted result: ``skeleton_px`` (K, 2) main path, ``curve_px`` (M, 2) the
    fitted Bezier, ``bezier_control_px``, ``bezier_rms_px``, ``points_cam`` and ``points_robot``
    (M, 3) lifted axis points (NaN where not valid), ``valid`` (M,), ``tip_px``,
    ``initial_pose`` (the closed-form pose array, where there was one), ``backbone_cam`` (37, 3)
    the fitted backbone in the camera frame, ``fit_cost``, ``fit_nfev`` (LM iterations),
    ``fit_std``, ``n_pieces``, ``tip_outside_px``, ``grid_skipped``, ``allowed_width`` (n + 2,)
    the span W of each parameter, ``excess_px`` and ``missing_px`` (the render check's two
    counts per outline pixel), ``misfit_px`` and ``misfit_xor`` (their sum, and in pixels).
    """

    name = "skeleton"

    DEFAULTS: ClassVar[dict] = {
        "degree": 5,
        "n_samples": 40,
        "refine": True,
        "min_length_px": None,
        "tip_offset": 1.0,
        "tip_model_offset": 0.0,
        "use_tip": False,
        "n_outline": 60,
        "curve_stride": 2,
        "grid_stride": 6,
        "grid_shape": None,
        "grid_step": (0.25, 0.4, 0.25),
        "n_model": 37,
        "grid_model": 11,
        "grid_occlusion": False,
        "smooth_px": 0,
        "min_piece_px": None,
        "partial_px": 3.0,
        "max_bend_std": np.radians(3.0),
        "grid_loss": 3.0,
        "coarse_scale": 4.0,
        "coarse_iter": 6,
        "hop_coarse_iter": None,
        "xtol": 1e-5,
        "early_cost": 25.0,
        "max_pixels": None,
        "scan_step": np.radians(2.5),
        "scan_tol": 4.0,
        "excess_px": 1.25,
        "missing_px": 40.0,
        "missing_ok_px": 5.0,
        "rough_clean": 0.006,
        "clean_excess_px": 0.75,
        "clean_misfit_px": 0.45,
        "clean_missing_ok_px": 0.5,
        "noise_ratio": 1.5,
        "missing_weight": 0.5,
        "pick_by_render": True,
        "lift_start": True,
        "n_grid": 5,
        "max_iter": 12,
        "hop_iter": None,
        "hops": (0.4, 0.8),
        "joint_hops": (),
        "search": "chain",
        "chain_step": 0.1,
        "chain_beam": None,
        "chain_out": 2.0,
        "chain_pre": 2.0,
        "chain_bend_step": 0.2,
        "alt_tol": 0.1,
        "early_render": 0.25,
        "grid_damaged": 5,
        "n_damaged": 8,
        "compiled_render": True,
        "thin_radius_px": None,
    }

    def __init__(self, scene, **options) -> None:
        super().__init__(scene, **options)
        o = self.options
        self.degree = int(o["degree"])
        self.n_samples = int(o["n_samples"])
        self.refine = bool(o["refine"])
        #: the scene's pixel scales; every pixel threshold left at None is a multiple of one
        self.scales = sc = scene_scales(scene)
        self.min_length_px = float(o["min_length_px"]) if o["min_length_px"] is not None else 0.6 * sc.radius_px
        self.tip_offset = float(o["tip_offset"])  # in radii, see _closed_form
        self.tip_model_offset = float(o["tip_model_offset"])  # radii before the end
        self.use_tip = bool(o["use_tip"])
        self.n_outline = int(o["n_outline"])
        self.curve_stride = int(o["curve_stride"])
        self.grid_stride = int(o["grid_stride"])
        self.grid_shape = self._grid_shape(o["grid_shape"], o["grid_step"])
        self.n_model = int(o["n_model"])
        self.grid_model = int(o["grid_model"])
        self.grid_occlusion = bool(o["grid_occlusion"])
        self.smooth_px = int(o["smooth_px"])
        self.min_piece_px = int(o["min_piece_px"]) if o["min_piece_px"] is not None else int((0.75 * sc.radius_px) ** 2)
        self.partial_px = float(o["partial_px"])
        self.max_bend_std = float(o["max_bend_std"])
        self.grid_loss = float(o["grid_loss"])
        self.coarse_scale = float(o["coarse_scale"])
        self.coarse_iter = int(o["coarse_iter"])
        self.hop_coarse_iter = int(o["hop_coarse_iter"]) if o["hop_coarse_iter"] is not None else self.coarse_iter
        self.xtol = float(o["xtol"])
        self.early_cost = float(o["early_cost"])
        self.max_pixels = int(o["max_pixels"]) if o["max_pixels"] is not None else int(0.1 * sc.width * sc.height)
        # thinning down-sampled by the largest factor that leaves the projected radius this wide
        thin = o["thin_radius_px"]
        self.thin_scale = max(1, int(sc.radius_px // float(thin))) if thin else 1
        self.scan_step = float(o["scan_step"])
        self.scan_tol = float(o["scan_tol"])
        self.excess_px = float(o["excess_px"])
        self.missing_px = float(o["missing_px"])
        self.missing_ok_px = float(o["missing_ok_px"])
        self.rough_clean = float(o["rough_clean"])
        self.clean_excess_px = float(o["clean_excess_px"])
        self.clean_misfit_px = float(o["clean_misfit_px"])
        self.clean_missing_ok_px = float(o["clean_missing_ok_px"])
        self.noise_ratio = float(o["noise_ratio"])
        self.missing_weight = float(o["missing_weight"])
        self.pick_by_render = bool(o["pick_by_render"])
        self.use_lift_start = bool(o["lift_start"])
        self.n_grid = int(o["n_grid"])
        self.max_iter = int(o["max_iter"])
        self.hop_iter = int(o["hop_iter"]) if o["hop_iter"] is not None else self.max_iter
        self.hops = tuple(float(v) for v in o["hops"])
        self.joint_hops = tuple(tuple(map(float, v)) for v in o["joint_hops"])
        self.search = str(o["search"])
        self.alt_tol = float(o["alt_tol"])
        self.early_render = None if o["early_render"] is None else float(o["early_render"])
        self.grid_damaged = int(o["grid_damaged"])
        self.n_damaged = int(o["n_damaged"])
        # the render check, compiled (``compiled_render`` False: the reference through an image)
        self._render = RenderCheck(scene, radius_px=sc.radius_px) if o["compiled_render"] else None
        if self.search not in ("chain", "grid"):
            raise ValueError(f"search must be 'chain' or 'grid', got {self.search!r}")
        self._chain = None
        if self.search == "chain":
            beam = 100 * max(scene.arm.n_segments - 1, 1)
            self._chain = ChainSearch(
                scene, sc.radius_px, step=float(o["chain_step"]), beam=int(o["chain_beam"] or beam),
                out_cost=float(o["chain_out"]), pre_cost=float(o["chain_pre"]), bend_step=o["chain_bend_step"],
            )  # fmt: skip
        self.T_robot_cam = invert_transform(scene.T_cam_robot)
        # fixed arc lengths of the reported backbone and of the distal-end check (the last 8 mm)
        L = scene.arm.length
        self._s_out = np.concatenate([np.linspace(0.0, L, N_BACKBONE), np.linspace(L - min(8.0, L), L, 5)])
        # the grid over the joint limits and where three backbone points of each of its poses
        # land in the image (half-way, three quarters, the tip), computed once per scene
        # (the chain search keeps its own table; this grid serves damaged masks)
        if self.search == "grid" or self.grid_damaged > 0:
            self._grid = grid_poses(scene.arm, self.grid_shape)
            T = scene.T_cam_robot
            P = arm_frames(scene.arm, self._grid, np.array([0.5, 0.75, 1.0]) * L)[0] @ T[:3, :3].T + T[:3, 3]
            H, W = scene.camera.shape
            self._grid_uv = project(scene.camera, P)
            u, v = self._grid_uv[..., 0], self._grid_uv[..., 1]
            self._grid_in = (P[..., 2] > 1e-3) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)

    def _grid_shape(self, shape, step) -> tuple:
        """The grid's points per axis: given, or enough for spacings ``step`` (first bend, later
        bends, yaw; rad) over the arm's joint limits, and 12 rolls."""
        if shape is not None:
            return tuple(int(v) for v in shape)
        arm = self.scene.arm
        s1, s2, sy = (float(v) for v in step)
        return (
            max(2, int(np.ceil((arm.bend_limit - 0.05) / s1)) + 1),
            max(2, int(np.ceil(2 * arm.bend_limit / s2)) + 1),
            max(1, int(np.ceil(2 * arm.yaw_limit / sy)) + 1) if arm.yaw_limit > 0 else 1,
            12,
        )

    # ------------------------------------------------------------------ the steps

    def estimate(self, frame: FlexFrame) -> FlexResult:
        raw = observed_mask(frame, self.scene.camera, segment=True, scene=self.scene)
        if isinstance(raw, FlexResult):
            return raw
        mask = self._arm_mask(raw)
        if mask is None:
            return FlexResult.failed(EMPTY_MASK)
        mask, on_border = mask
        path = skeleton_path(mask, on_border=on_border, max_pixels=self.max_pixels, min_scale=self.thin_scale)
        stub = path is None or arc_length_px(path.uv_px)[-1] < self.min_length_px
        if stub:
            # a stub of the arm (mostly out of view): no skeleton to speak of, but a pose the
            # fit and the judge can weigh; a line through the mask's deepest point stands in
            path = self._stub_path(mask, on_border, path)
            if path is None:
                return FlexResult.failed(NO_ARM)
        bez = self._curve(path.uv_px)
        if bez is None:
            return FlexResult.failed(NO_ARM)
        curve = bez.sample(self.n_samples)
        contour, cborder = silhouette_contour(mask)
        tip_px, tip_ok = self._tip(mask, bez)
        extras = {
            "skeleton_px": path.uv_px,
            "curve_px": curve,
            "bezier_control_px": bez.control,
            "bezier_rms_px": bez.rms,
            "tip_px": tip_px if tip_ok else None,
            "mask_area": int(mask.sum()),
            "stub": stub,
        }
        starts = self._lifted_start(mask, curve, contour, cborder, tip_px, tip_ok, path, extras)
        if not self.refine:
            if not starts:
                # typically the arm curls back over itself and the mask is one blob
                return FlexResult.failed(solver_failed("no-depth"), **extras)
            return FlexResult(PCCPose.from_array(canonical_array(starts[0])), OK, extras=extras)
        # pieces of the arm cut off by an occluder: other large components join the outline
        pieces, n_more = self._other_pieces(raw, mask)
        extras["n_pieces"] = 1 + n_more
        seen = mask | pieces if pieces is not None else mask
        field, origin = edge_field(seen)
        cover = self._coverage_points(curve, contour, cborder, tip_px if tip_ok else None, pieces)
        # the mask's own boundary roughness (pixels a 3x3 median flips, per outline pixel) tells
        # a clean mask (smooth outline: tighter limits, and a render's pixels off the mask count
        # fully in the pick) from a damaged one (noise or an occluder's edges)
        L = max(boundary_length_px(seen), 1)
        rough = np.count_nonzero(cv2.medianBlur(seen.view(np.uint8) * 255, 3).view(bool) ^ seen) / L
        extras["roughness_px"] = rough
        self._missing_w = 1.0 if rough < self.rough_clean else self.missing_weight
        fit, split = self._fit(field, origin, cover, bez, tip_px, tip_ok, path, starts, extras, seen)
        return self._result(fit, split, field, origin, cover, seen, extras)

    def _arm_mask(self, raw):
        """The arm's component, holes filled, optionally median-filtered, and whether it touches
        the image border; None when nothing is left."""
        mask = clean_mask(raw, keep="border-component")
        on_border = touches_border(mask)
        if self.smooth_px > 1:
            # a median filter of the mask removes boundary jitter of noisy masks
            mask = cv2.medianBlur(mask.view(np.uint8), self.smooth_px | 1).view(bool)
        return (mask, on_border) if mask.any() else None

    def _stub_path(self, mask, on_border: bool, path) -> SkeletonPath | None:
        """A stand-in for the skeleton path of a mask too short for one (None when the mask is
        smaller than an arm piece): from the root end (the short path's, else the middle of the
        mask's pixels on the image border, else its deepest point) through the mask's deepest
        point (its distance transform's maximum, the image border counting as the mask's edge) to
        where that line leaves the mask."""
        if mask.sum() < self.min_piece_px:
            return None
        H, W = mask.shape
        dt = cv2.distanceTransform(np.pad(mask.view(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        cv, cu = np.unravel_index(int(np.argmax(dt)), dt.shape)
        c = np.array([cu, cv], float)
        if path is not None:
            r = np.asarray(path.uv_px[0], float)
        elif on_border:
            edge = np.zeros_like(mask)
            edge[[0, -1], :], edge[:, [0, -1]] = mask[[0, -1], :], mask[:, [0, -1]]
            vv, uu = np.nonzero(edge)
            r = np.array([uu.mean(), vv.mean()])
        else:
            r = c
        d = c - r
        if np.linalg.norm(d) < 1.0:
            # no direction from the root: the mask's principal axis
            vv, uu = np.nonzero(mask)
            d = np.linalg.eigh(np.cov(np.vstack([uu, vv])))[1][:, -1]
        d = d / np.linalg.norm(d)
        t = np.arange(0.0, float(np.hypot(H, W)))
        line = c + t[:, None] * d
        ui, vi = np.round(line).astype(int).T
        ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        ok &= np.cumprod(ok & mask[np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)]).astype(bool)
        end = line[ok][-1] if ok.any() else c
        if np.linalg.norm(end - r) < 2.0:
            return None
        n = max(int(np.ceil(np.linalg.norm(end - r))), 8)
        uv = r + np.linspace(0.0, 1.0, n)[:, None] * (end - r)
        tip_out = bool(end[0] <= 1 or end[1] <= 1 or end[0] >= W - 2 or end[1] >= H - 2)
        return SkeletonPath(uv, on_border, tip_out, 1, n)

    def _curve(self, uv) -> BezierFit | None:
        """The robust Bezier of the skeleton path (at most about 80 of its points), or None."""
        step = max(1, len(uv) // 80)
        sub = np.vstack([uv[::step], uv[-1:]]) if (len(uv) - 1) % step else uv[::step]
        try:
            return fit_bezier(sub, self.degree, f_scale=1.0, n_refine=1)
        except ValueError:
            return None

    def _lifted_start(self, mask, curve, contour, cborder, tip_px, tip_ok, path, extras) -> list:
        """The closed-form pose from the lifted curve (a list of one, or empty); records the
        lifted points in ``extras``."""
        cam, arm = self.scene.camera, self.scene.arm
        pts_cam, _, valid, w_px = lift_curve(cam, arm.radius, curve, contour, cborder)
        # points near the tip see the end disc, not the tube's width
        L_px = arc_length_px(curve)
        valid &= ~((L_px[-1] - L_px) < 1.5 * np.nan_to_num(w_px) + 2.0)
        extras.update(
            points_cam=np.where(valid[:, None], pts_cam, np.nan),
            points_robot=np.where(valid[:, None], transform_points(self.T_robot_cam, pts_cam), np.nan),
            valid=valid,
        )
        if valid.sum() < 4 or not (self.use_lift_start or not self.refine):
            return []
        q0 = self._closed_form(pts_cam[valid], curve[valid], tip_px, tip_ok, path)
        extras["initial_pose"] = q0
        return [q0]

    def _fit(self, field, origin, cover, bez, tip_px, tip_ok, path, starts, extras, seen):
        """The tube fit: the closed-form start, the grid where needed, the distal-bend hops.

        Between the fits of these starts the one whose render differs least from the mask wins
        (the tube cost is blind where the model leaves the image); returns it and that count.
        """
        arm, cam, T = self.scene.arm, self.scene.camera, self.scene.T_cam_robot
        use_tip = self.use_tip and tip_ok and not path.tip_on_border
        tip_dir = None
        if use_tip:
            d = bez.tangent(np.array([1.0]))[0]
            tip_dir = d / max(np.linalg.norm(d), 1e-12)
        kw = dict(tip_px=tip_px if use_tip else None, tip_dir=tip_dir, origin_px=origin)

        # every fitted start and its render misfit: the hypotheses the judgement compares
        alts = self._alts = []

        def choose(X, cost):
            # every start is iterated to the end and the one whose render fits the mask best wins
            # (a pose that leaves the view, or swallows the camera, has a low tube cost)
            alts.extend((X[i].copy(), self._score(X[i], seen)) for i in range(len(X)))
            return min(range(len(X)), key=lambda i: (self._score(X[i], seen), cost[i]))

        def run(X, max_iter=self.max_iter, coarse_iter=self.coarse_iter):
            multi = dict(n_multi=max_iter + coarse_iter + 1, choose=choose) if self.pick_by_render else {}
            f = fit_pcc_to_mask(
                arm, T, cam, field, np.array(X), curve_px=cover, max_iter=max_iter, n_model=self.n_model,
                coarse_scale=self.coarse_scale, coarse_iter=coarse_iter, xtol=self.xtol, **multi, **kw,
            )  # fmt: skip
            if len(X) == 1 and self.pick_by_render:
                alts.append((f.q.copy(), self._score(f.q, seen)))
            return f

        fit = None
        if starts and self.early_cost > 0:
            # the closed-form start alone first: where its fit already sits at the noise level
            # the grid cannot do better and is skipped; otherwise the grid's starts are fitted
            # and the cheaper of the two fits is kept
            fit = run(starts)
        # a clean, whole mask; else damaged: a rough outline, or pieces cut off by an occluder
        # (whose edge ends the skeleton curve, so its far end is no tip)
        clean = self._missing_w == 1.0 and extras.get("n_pieces", 1) == 1 and not extras["stub"]
        skip_grid = fit is not None and fit.cost <= self.early_cost
        if fit is not None and not skip_grid and self.early_render is not None:
            # ... or where its render matches a clean, whole mask to the render noise (the
            # tube cost's noise level differs between scenes, the render's per outline pixel not)
            skip_grid = clean and self._score(fit.q, seen) <= self.early_render
        extras["grid_skipped"] = skip_grid
        if not skip_grid and (self.n_grid > 0 or not starts):
            grid = []
            if self._chain is not None:
                # on a damaged mask the mask's far end may be an occluder's edge: no tip term
                tip_seen = tip_ok and not path.tip_on_border and clean
                extra = None
                if extras.get("n_pieces", 1) > 1:
                    # the skeleton of every piece counts as the curve
                    (x0, y0), (h, w) = origin, field.shape
                    extra = np.argwhere(skeletonize(seen[y0 : y0 + h, x0 : x0 + w]))[:, ::-1] + [x0, y0]
                grid += list(self._chain.search(
                    field, origin, bez.sample(self.n_samples), tip_px if tip_seen else None,
                    tip_in_view=not path.tip_on_border, n_best=max(self.n_grid if clean else self.n_damaged, 1),
                    extra_px=extra,
                    on_curve=not extras["stub"],
                ))  # fmt: skip
            n_old = max(self.n_grid, 1) if self._chain is None else (0 if clean else self.grid_damaged)
            if n_old > 0:
                # the tube-cost grid (search="grid"; with the chain search its best few join the
                # starts on damaged masks, where the chain's image score misreads an occluder)
                grid += list(grid_starts(
                    arm, T, cam, field, curve_px=cover[:: self.grid_stride], n_best=n_old,
                    n_model=self.grid_model, self_occlusion=self.grid_occlusion, loss_scale=self.grid_loss,
                    poses=self._grid_candidates(field, origin, path.tip_on_border), **kw,
                ))  # fmt: skip
            if fit is None:
                fit = run([*starts, *grid])
            else:
                fit = self._better(fit, run(grid), seen)
        if fit is None:
            fit = run(starts)
        hops = self._hops(fit.q)
        if hops:
            fit = self._better(fit, run(hops, max_iter=self.hop_iter, coarse_iter=self.hop_coarse_iter), seen)
        return fit, self._split(fit.q, seen)

    def _split(self, q, seen) -> tuple[int, int, int]:
        """Mask pixels outside the pose's render, render pixels off the mask, and the mask's
        outline length (:func:`.judge.render_split`; the last few poses cached)."""
        key = np.asarray(q, dtype=float).tobytes()
        cache = getattr(self, "_split_cache", None)
        if cache is None or cache[0] is not seen:
            cache = self._split_cache = (seen, {})
        if key not in cache[1]:
            if self._render is not None:
                cache[1][key] = self._render.split(q, seen)
            else:
                cache[1][key] = render_split(self.scene, q, seen, radius_px=self.scales.radius_px)
        return cache[1][key]

    def _score(self, q, seen) -> float:
        """The render misfit a pick minimises, per outline pixel: mask pixels the render leaves
        out count fully (nothing but the arm makes them), render pixels missing from the mask
        ``missing_weight`` (an occluder may hide them)."""
        e, m, L = self._split(q, seen)
        return (e + getattr(self, "_missing_w", self.missing_weight) * m) / max(L, 1)

    def _better(self, a: TubeFit, b: TubeFit, seen) -> TubeFit:
        """The fit whose render fits the mask better (:meth:`_score`; the lower cost on a tie)."""
        return b if (self._score(b.q, seen), b.cost) < (self._score(a.q, seen), a.cost) else a

    def _grid_candidates(self, field, origin, tip_on_border: bool) -> np.ndarray:
        """The grid poses whose backbone agrees with the mask's extent: each of their three
        points that lands in the image lies within ``radius_px + 0.2 length_px`` of the mask
        (a grid cell's reach), and the tip lands in the image unless the mask's tip is cut by
        the border. (A pose that points out of the image leaves few residuals and so a low
        cost; this keeps it out.) The whole grid when fewer than ``n_grid`` poses remain."""
        h, w = field.shape
        u = self._grid_uv[..., 0] - origin[0]
        v = self._grid_uv[..., 1] - origin[1]
        in_crop = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        d = np.full(u.shape, np.inf)
        d[in_crop] = lookup(field, u[in_crop], v[in_crop])
        tol = self.scales.radius_px + 0.2 * self.scales.length_px
        keep = np.all((d <= tol) | ~self._grid_in, axis=1)
        if not tip_on_border:
            keep &= self._grid_in[:, -1]
        if np.count_nonzero(keep) < max(self.n_grid, 1):
            return self._grid
        return self._grid[keep]

    def _hops(self, q) -> list:
        """Restarts from the fit: each bend after the first, the weakly observed ones (they move
        the tip mostly along the line of sight, and trade against each other on three
        segments), stepped both ways by each of ``hops``; then the first
        bend traded against the distal one by each of ``joint_hops`` (the tip stays roughly in
        place)."""
        if not self.hops:
            return []
        n = self.scene.arm.n_segments
        out = []
        for j in range(min(1, n - 1), n):
            for dq in self.hops:
                for sign in (1.0, -1.0):
                    x = q.copy()
                    x[j] += sign * dq
                    out.append(x)
        for da, db in self.joint_hops:
            for sign in (1.0, -1.0):
                x = q.copy()
                x[0] += sign * da
                x[n - 1] += sign * db
                out.append(x)
        return out

    def _result(self, fit: TubeFit, split, field, origin, cover, seen, extras) -> FlexResult:
        """The result of a fit with an honest status and sigma (SPEC section 5, :mod:`.judge`).

        Each parameter's sigma is at least ``W / sqrt(12)`` for the span ``W`` of the values the
        outline cannot tell from the fit's (swept over the joint limits); ``poor-fit`` where more
        mask pixels lie outside the pose's render than ``excess_px`` per outline pixel (or
        render pixels off the mask beyond ``missing_px``); the distal bend's sigma covers its
        range where the distal end lies off the mask or the render's pixels off the mask exceed
        the noise; ``uncertain`` where a sigma exceeds ``max_bend_std``; ``ok`` otherwise.
        """
        arm, cam, T = self.scene.arm, self.scene.camera, self.scene.T_cam_robot
        q, cost = fit.q, fit.cost
        extras.update(fit_cost=fit.cost, fit_nfev=fit.nfev, fit_std=fit.std)
        P_out = arm_frames(arm, q, self._s_out)[0] @ T[:3, :3].T + T[:3, 3]
        tip_out = self._tip_outside(P_out[N_BACKBONE:], field, origin)
        extras["tip_outside_px"] = tip_out
        extras["backbone_cam"] = P_out[:N_BACKBONE]
        n = arm.n_segments
        lo = np.concatenate([np.full(n, -arm.bend_limit), [-arm.yaw_limit, -np.pi]])
        res = mask_residuals(arm, T, cam, field, curve_px=cover, origin_px=origin, n_model=self.n_model)
        W = allowed_widths(res, q, lo, -lo, step=self.scan_step, tol=self.scan_tol)
        std = np.where(np.isfinite(fit.std), fit.std, 0.0)
        std = np.maximum(std, W / np.sqrt(12.0))
        # other fitted hypotheses whose render fits the mask about as well (within ``alt_tol``
        # per outline pixel): the mask cannot tell them from the answer (a middle bend traded
        # against the distal one), so each sigma covers the farthest such one
        best = self._score(q, seen)
        spread = np.zeros_like(std)
        for x, sc in getattr(self, "_alts", []):
            if sc <= best + self.alt_tol:
                d = np.abs(np.asarray(x, float) - q)
                d[-1] = abs(np.angle(np.exp(1j * d[-1])))
                spread = np.maximum(spread, d)
        std = np.maximum(std, spread / np.sqrt(3.0))
        extras["alt_spread"] = spread
        excess, missing, L = split
        excess_px, missing_px = excess / max(L, 1), missing / max(L, 1)
        extras.update(
            allowed_width=W, misfit_px=(excess + missing) / max(L, 1), misfit_xor=excess + missing,
            excess_px=excess_px, missing_px=missing_px,
        )  # fmt: skip
        clean = extras["roughness_px"] < self.rough_clean
        missing_ok = self.clean_missing_ok_px if clean else self.missing_ok_px
        if tip_out > self.partial_px or missing_px - self.noise_ratio * excess_px > missing_ok:
            # the fitted distal end lies off the mask, or more of the render than the boundary
            # noise explains: an occluder may hide that part, or the distal bend is wrong; it
            # is a guess over its range
            std[n - 1] = max(std[n - 1], 2.0 * arm.bend_limit / np.sqrt(12.0))
        if extras.get("stub"):
            # a stub of the arm pins the pose locally at best: another pose far off may render
            # it as well (the search has no skeleton to go by), so every parameter is a guess
            span = np.r_[np.full(n, 2.0 * arm.bend_limit), 2.0 * arm.yaw_limit, 2.0 * np.pi]
            std = np.maximum(std, span / np.sqrt(12.0))
        # a clean, whole mask: a right pose's render differs from it by the render's own noise
        # (both counts together up to 0.30 per outline pixel on random scenes 2000-2003, 0.38
        # on the default scene's supersampled masks); more is a pose the search got wrong
        beyond = clean and extras.get("n_pieces", 1) == 1 and excess_px + missing_px > self.clean_misfit_px
        if excess_px > (self.clean_excess_px if clean else self.excess_px) or missing_px > self.missing_px or beyond:
            status = POOR_FIT
        elif not np.max(std) <= self.max_bend_std:
            status = UNCERTAIN
        else:
            status = OK
        return FlexResult(PCCPose.from_array(canonical_array(q)), status, cost, std, extras)

    # ------------------------------------------------------------------ helpers

    def _tip_outside(self, P_distal, field, origin) -> float:
        """How far (px) the fitted distal end (camera-frame points) lies outside the mask, 0 when on it."""
        uv = project(self.scene.camera, P_distal)
        H, W = self.scene.camera.shape
        inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 2) & (uv[:, 1] > 1) & (uv[:, 1] < H - 2)
        if not inside.any():
            return 0.0
        d = lookup(field, uv[inside, 0] - origin[0], uv[inside, 1] - origin[1])
        return float(max(0.0, d.max()))

    def _other_pieces(self, raw, mask):
        """Union of the raw mask's other components of arm-like size (or None), and their count."""
        rest = (np.asarray(raw) > 0) & ~mask
        if not rest.any():
            return None, 0
        _, labels, stats, _ = cv2.connectedComponentsWithStats(rest.view(np.uint8), connectivity=8)
        big = np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= self.min_piece_px)[0] + 1
        if big.size == 0:
            return None, 0
        return np.isin(labels, big), int(big.size)

    def _closed_form(self, P_cam, curve_valid, tip_px, tip_ok, path):
        """Closed-form pose from lifted axis points (see :func:`.lift.initial_pose`)."""
        arm, cam = self.scene.arm, self.scene.camera
        P_rob = transform_points(self.T_robot_cam, P_cam)
        # arc lengths: 3D distances along the lifted curve, counted back from the tip
        seg = np.linalg.norm(np.diff(P_rob, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        tip_s = arm.length - self.tip_offset * arm.radius
        if tip_ok and not path.tip_on_border:
            # distance from the last valid point to the tip, at that point's depth
            gap = np.linalg.norm(P_cam[-1]) * (np.linalg.norm(tip_px - curve_valid[-1]) / cam.fx)
            s_pts = tip_s - (cum[-1] - cum) - gap
        else:
            s_pts = arm.length - (cum[-1] - cum) - arm.tip_length
        return initial_pose(arm, P_rob, s_pts)

    def _coverage_points(self, curve, contour, on_border, tip_px, pieces=None):
        """Mask points the model's tube must cover: skeleton curve, outline, tip, then the
        outline of the cut-off pieces (px)."""
        c = contour[~on_border]
        step = max(1, len(c) // self.n_outline)
        pts = [curve[:: self.curve_stride], c[::step]]
        if tip_px is not None:
            pts.append(np.asarray(tip_px, dtype=float)[None])
        if pieces is not None:
            pc, pb = silhouette_contour(pieces)
            pts.append(pc[~pb][:: max(1, len(pc) // 20)])
        return np.vstack(pts)

    def _tip(self, mask, bez: BezierFit):
        """The mask's far end along the curve's end tangent (distorted px), and whether found."""
        H, W = mask.shape
        end = bez(np.array([1.0]))[0]
        d = bez.tangent(np.array([1.0]))[0]
        nd = np.linalg.norm(d)
        if nd < 1e-9:
            return end, False
        d /= nd
        steps = np.arange(0.0, self.scales.diagonal_px, 0.5)
        pts = end[None, :] + steps[:, None] * d[None, :]
        ui, vi = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        on = np.zeros(len(pts), bool)
        on[inside] = mask[vi[inside], ui[inside]]
        if not on[0]:
            return end, True
        k = int(np.argmin(on)) if not on.all() else len(on) - 1
        if not inside[k]:
            return pts[max(k - 1, 0)], False
        return pts[max(k - 1, 0)], True
