"""The silhouette fit's solver: the compiled model of one scene and everything that fits it to a mask.

:class:`SilhouetteSolver` is built once per scene (the CasADi model and its kernels are compiled
in its constructor) and then fits poses to distance images of masks (:mod:`poseflex_classic.flex.mask`,
outside > 0, in pixels). Its results are :class:`FitSolution` objects. The public steps are the
ones an estimator or a tracker composes:

- :meth:`~SilhouetteSolver.distance_image` (the whole padded image, raw: what the cold search
  scores) and :meth:`~SilhouetteSolver.local_distance_image` (cropped to the mask and smoothed:
  what warm solves use);
- :meth:`~SilhouetteSolver.solve`: bounded Levenberg-Marquardt from one start (a warm solve);
  :meth:`~SilhouetteSolver.refine`: a full solve from a short run's end, kept when it is better;
- :meth:`~SilhouetteSolver.grid_starts` (the best distinct poses of the coarse grid, scored in one
  batched call by :meth:`~SilhouetteSolver.score_poses`) and
  :meth:`~SilhouetteSolver.refine_distinct` (the best distinct short runs, refined);
- :meth:`~SilhouetteSolver.cold_search`: the whole cold search (grid, optional extra starts such
  as the skeleton's, bend rescans, escalation, choice by rendered mask, final polish);
- :meth:`~SilhouetteSolver.sigma` (the one-sigma per parameter) and
  :meth:`~SilhouetteSolver.pixel_misfit` (pixels where the rendered and observed masks differ).

The residuals, costs and the cover tests are in :mod:`poseflex_classic.flex.fit.estimator`'s module
docstring; the compiled kernels in :mod:`poseflex_classic.flex.fit._kernel`.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from ..._cache import cache_dir, cache_key, trusted_file
from ..base import OK, POOR_FIT, UNCERTAIN, solver_failed
from ..mask import _mask_box, mask_signed_distance, signed_distance_crop, smooth_distance
from ..model.arm import PCCPose, canonical_array, wrap_angle
from ..model.scales import scene_scales
from ..sim.render import _NEAR_MM, render_coverage_box
from . import _kernel as _k
from .casadi_model import build_rim_model, build_silhouette_model

__all__ = [
    "HULL_TOL_PX",
    "SHORT_ITER",
    "FitJudgement",
    "FitSolution",
    "Residuals",
    "SilhouetteSolver",
    "boundary_pixels",
    "outline_roughness",
    "poses_close",
]

_TWO_PI = 2.0 * math.pi
#: The self-occlusion test counts a pixel as inside the model's silhouette within this distance of
#: it: half a pixel (0.0, the exact silhouette, cost 10 points of beta Acc5 on G3 seed 100;
#: 0.5 is what OpenCV's fill drew before the renderer took out its overfill).
HULL_TOL_PX = 0.5
#: Levenberg-Marquardt iterations of a short run (a start's first look at its basin).
SHORT_ITER = 6
#: Poses per call of the compiled batched model (the start table is evaluated in such chunks).
_BATCH = 96
_COVER_CHUNK = 64  # start-table rows whose cover term is computed at a time (_ranked_table)
_COVER_GROW = 1.25  # the cover test's tube, times the projected half-width (see cover_cost)
#: Version of the start table's layout and arithmetic (part of its cache key).
_TABLE_VERSION = "start-table-2"


@dataclass(frozen=True, eq=False)
class FitSolution:
    """One solve's result.

    Attributes
    ----------
    q : (n + 2,) ndarray
        The pose as solved (bends, yaw, roll; not canonical, roll not wrapped).
    cost : float
        Huber cost of the residuals, plus the mask's cover term (:meth:`SilhouetteSolver.cover_cost`)
        and the bends' prior when the solve carried it.
    rms_px : float
        Weighted RMS residual over the active points (px; NaN when none is active).
    iterations : int
        Levenberg-Marquardt iterations.
    residuals : (R,) ndarray
        The data's residuals at ``q`` (px), see :class:`Residuals`.
    jacobian : (R, n + 2) ndarray
    active : (R,) ndarray
        1.0 where a residual counts, 0.0 where its point is gated out.
    status : str
        ``"ok"``, or ``solver: non-finite`` when the solve left the finite numbers.
    sigma : (n + 2,) ndarray, optional
        One-sigma per parameter (rad), set by :meth:`SilhouetteSolver.with_sigma`.
    misfit : float, optional
        Pixels where the rendered and observed masks differ, where the search computed it.
    rivals : tuple of (q, cost, misfit)
        The other distinct solutions the cold search compared by their rendered masks (empty
        after a warm solve); :meth:`SilhouetteSolver.judge` widens the sigma to span those that
        explain the mask about as well.
    """

    q: np.ndarray
    cost: float
    rms_px: float
    iterations: int
    residuals: np.ndarray
    jacobian: np.ndarray
    active: np.ndarray
    status: str = OK
    sigma: np.ndarray | None = None
    misfit: float | None = None
    rivals: tuple = ()

    @property
    def ok(self) -> bool:
        """True when the pose and the cost are finite."""
        return self.status == OK

    @property
    def pose(self) -> PCCPose:
        """:attr:`q` as a pose (canonical form: ``pose.canonical()``)."""
        return PCCPose.from_array(self.q)

    @property
    def n_active(self) -> int:
        """Number of active residuals."""
        return int(self.active.sum())


@dataclass(frozen=True, eq=False)
class Residuals:
    """The residuals of a pose against a distance image (:meth:`SilhouetteSolver.residuals`).

    Rows: ``M`` backbone centres, ``M`` left and ``M`` right edge points, the tip cap.

    Attributes
    ----------
    values : (3 M + 1,) ndarray
        Residuals (px).
    jacobian : (3 M + 1, n + 2) ndarray
    active : (3 M + 1,) ndarray
        1.0 where a residual counts.
    covered : (3 M + 1,) bool ndarray
        Points the model's own tube hides (one-sided residuals).
    packed : ndarray
        The model's output at the pose (:meth:`SilhouetteModel.unpack` splits it).
    """

    values: np.ndarray
    jacobian: np.ndarray
    active: np.ndarray
    covered: np.ndarray
    packed: np.ndarray


@dataclass(frozen=True, eq=False)
class FitJudgement:
    """What a solution's row says (:meth:`SilhouetteSolver.judge`, SPEC section 5).

    Attributes
    ----------
    status : str
        ``ok``, ``uncertain`` (some parameter is not determined by the mask) or ``poor-fit``
        (the solution's rendered mask disagrees with the observed one beyond the noise model).
    std : (n + 2,) ndarray
        One-sigma per parameter (rad): the calibrated Gauss-Newton sigma, widened to ``W /
        sqrt(12)`` for a parameter whose cost stays flat over a range of width ``W``.
    misfit_px : float
        Pixels where the rendered and observed masks differ.
    misfit_tol_px : float
        The noise model's limit on it (``poor_fit_misfit`` times the mask's outline pixels).
    spread : (n + 2,) ndarray
        Width (rad) of the range each parameter's cost allows (0 where it was not probed).
    """

    status: str
    std: np.ndarray
    misfit_px: float
    misfit_tol_px: float
    spread: np.ndarray


def boundary_pixels(mask) -> int:
    """Pixels of ``mask`` with a 4-neighbour outside it (the outline's length in pixels).

    >>> m = np.zeros((5, 5), bool); m[1:4, 1:4] = True
    >>> boundary_pixels(m)
    8
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    inner = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderType=cv2.BORDER_REPLICATE)
    return int(np.count_nonzero(m) - np.count_nonzero(inner))


def outline_roughness(mask) -> int:
    """Pixels that a 5 x 5 median filter flips in ``mask``: the outline's noise, which no pose's
    render can follow (about 0 on a clean mask, the flipped pixels on a noisy one).

    >>> m = np.zeros((9, 9), bool); m[2:7, 2:7] = True; m[0, 0] = True
    >>> outline_roughness(m) >= 1
    True
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8) * np.uint8(255)
    return int(np.count_nonzero(cv2.medianBlur(m, 5) != m))


def poses_close(a, b, tol: float = 0.5) -> bool:
    """Whether poses ``a`` and ``b`` differ by less than ``tol`` in every parameter (the roll,
    last, wrapped as :func:`poseflex_classic.flex.model.arm.wrap_angle` does). In plain Python: it runs
    thousands of times per frame on four numbers.

    >>> poses_close(np.array([0.1, 0.0, 0.0, 3.1]), np.array([0.2, 0.0, 0.0, -3.1]))
    True
    """
    a, b = a.tolist(), b.tolist()
    for x, y in zip(a[:-1], b[:-1], strict=True):
        if not abs(x - y) < tol:
            return False
    return abs(math.pi - (math.pi - (a[-1] - b[-1])) % _TWO_PI) < tol


_close = poses_close


def _distinct(sols):
    """``sols`` by cost, each one within 0.02 (:func:`poses_close`) of a cheaper one left out."""
    out = []
    for c in sorted(sols, key=lambda r: r.cost):
        if not any(_close(c.q, d.q, 0.02) for d in out):
            out.append(c)
    return out


class SilhouetteSolver:
    """The silhouette fit's model of one scene and its solver (built once, reused per frame).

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
        Cold-start candidates refined (from the coarse grid).
    n_finish : int
        Distinct candidates (best after the short runs) that are refined to convergence.
    sigma_scale : float or (n + 2,) array_like
        Factor on the Gauss-Newton one-sigma per parameter (see
        :mod:`poseflex_classic.flex.fit.estimator`). The default was fitted on two-segment random
        scenes (1002 and 1003, 19 ``ok`` rows of boundary-noise masks;
        ``benchmarks/calibrate_sigma.py --scene-seeds``: the 68th percentile of
        ``|error| / sigma``; the default scene alone gave 5.35, 5.55, 3.18, 3.92); for another
        number of segments its median is used.
    cover_margin_px : float
        A point counts as hidden by the model's own tube this far inside its silhouette.
    centre_weight, cap_weight : float
        Weights of the backbone-centre residuals and of the tip cap's (the edge points weigh 1).
    rescan_bends : tuple of float, optional
        Values the distal bends restart from, around the best cold solution (empty: none;
        None: ``+-0.371 bend_limit``, +-0.7 rad at SPEC's default limit).
    skip_grid_px : float, optional
        Without ``grid_first``: when the fit from the extra (skeleton) starts has an RMS residual
        below this, the coarse grid of starts is skipped (0: never; None: ``0.025 radius_px``,
        the scene's projected radius, :func:`~poseflex_classic.flex.model.scales.scene_scales`, ``straight_radius_px``).
    exact_cover : bool
        Decide which edge points the model's own tube hides from the model's silhouette
        (:meth:`covered`) rather than from capsules around the backbone.
    select_ratio : float
        Distinct basins whose cost is within this factor of the lowest are told apart by their
        rendered masks (:meth:`pixel_misfit`).
    render_margin : float
        A candidate beyond ``select_ratio`` whose rendered mask differs from the observed one
        in fewer pixels than the pick's by more than this many times the mask's outline pixels
        wins (:meth:`_render_override`; 0: the outline cost's ratio alone). Random scenes
        1000-1015 (two segments, tuning): misses 46 -> 31 of 480 frames with the next two.
    edge_slack : float
        A point ``d`` px beyond the image's edge is charged only past ``edge_slack d`` px from
        the mask replicated beyond the edge (an arm leaving the image at an angle runs beside
        that replication; :func:`~poseflex_classic.flex.fit._kernel.residuals`).
    inactive_charge : float
        The fixed charge of a point out of the view, times ``huber_px^2 / 2``. With the full
        charge a wrong pose that keeps more of the arm in the image beats the right one when
        the arm leaves the view; the mask's cover term (``cover_samples``) keeps poses from
        leaving the view to escape the outline's cost.
        When the cold pick's rendered mask differs from the observed one in more than
        ``escalate_misfit`` times the mask's area or ``escalate_outline`` times its outline
        pixels (:func:`boundary_pixels`; a right pose differs by about 0.3 of them on clean
        masks), ``n_escalate`` further distinct table starts are tried, up to
        ``escalate_rounds`` times, and the candidates' rendered masks pick.
    step_tol, cost_rtol : float
        The solver stops when the largest parameter step (rad) falls below ``step_tol`` or a
        step lowers the cost by less than ``cost_rtol`` times the cost. Loose values (1e-3)
        save about 15 % of the residual evaluations on clean masks but lose accuracy on
        occluded ones, where steps are small and many.
    grid_first : bool
        Start the cold search from the coarse grid and try the extra starts only when that fits
        worse than ``skip_skeleton_px`` (the default); otherwise the extra starts come first.
    skip_skeleton_px : float, optional
        With ``grid_first``: the RMS residual (px) below which the extra starts are not tried
        (None: ``0.05 radius_px``).
    sdf_smooth_px : float
        Gaussian blur (px) of the mask's distance image (:func:`~poseflex_classic.flex.mask.smooth_distance`): without it a
        solve stops where the staircase of the mask's outline happens to stop it.
    bend_prior : float
        Weight (px^2 per rad^2 of cost) of a prior pulling the bends toward straight, in the cold
        search's final solve only (and in a tracker's warm solves). Where the mask does not show
        a distal bend (the segment hidden behind the proximal one for a wide range of bends; 8.7 %
        of clean G3 frames) every bend of that range fits equally, and the least one is returned
        instead of wherever the search's start left it. Where the bend is seen, the cost's own
        curvature in it is over 4 x 10^4 times this on 99 % of frames (274 clean G3 frames; median 2 x 10^6), so the pull there
        is under 0.0015 degrees per radian of bend. (0.1 did the same on hidden bends but cost
        2 degrees of beta median on occluded masks, where the bend is seen only weakly.) 0 turns
        it off.
    pad_px : int, optional
        Padding of the distance images (px): points up to half of it beyond the image's edge
        count one-sided (None: ``2 radius_px``, clipped to 16-128; 48 on the default scene).
    grid_rolls, grid_first_bends, grid_distal_bends, grid_yaws : int, optional
        Cells per parameter of the start table, which covers the whole pose space the arm's
        limits allow (:meth:`_start_grid`): rolls over the circle, the first bend over
        ``(0, bend_limit]`` (canonical form), each distal bend over ``+-bend_limit``, the yaw
        over ``+-yaw_limit``; a start sits at each cell's centre. None for the distal bends:
        7 for two segments, 5 for three or more.
    cover_samples : int
        Mask pixels whose cover by the tube also ranks the start table (:meth:`table_scores`)
        and is part of every solution's cost (:meth:`cover_cost`); 0: the outline cost alone.
    n_hop, hop_directions, hop_steps : int, int, tuple of float
        After the cold search, short runs start ``hop_steps`` (rad) either way along the
        pick's ``hop_directions`` weakest directions of curvature (bends and yaw), the
        ``n_hop`` best distinct ones are finished and :meth:`_select` picks (:meth:`_hop`);
        0: none.
    """

    #: option name -> default (what :class:`SilhouetteFitEstimator` passes on)
    DEFAULTS: ClassVar[dict] = {
        "n_samples": 32,
        "huber_px": 1.5,
        "max_iter": 25,
        "n_starts": 4,
        "n_finish": 2,
        "sigma_scale": (4.30, 4.83, 4.19, 3.40),
        "cover_margin_px": 1.0,
        "centre_weight": 0.5,
        "cap_weight": 3.0,
        "rescan_bends": None,
        "skip_grid_px": None,
        "exact_cover": True,
        "select_ratio": 1.6,
        "render_margin": 0.25,
        "edge_slack": 1.0,
        "inactive_charge": 0.3,
        "n_escalate": 8,
        "escalate_misfit": 0.08,
        "escalate_outline": 0.7,
        "escalate_rounds": 2,
        "step_tol": 1e-4,
        "cost_rtol": 0.0,
        "grid_first": True,
        "skip_skeleton_px": None,
        "sdf_smooth_px": 0.7,
        "bend_prior": 0.01,
        "pad_px": None,
        "grid_rolls": 16,
        "grid_first_bends": 5,
        "grid_distal_bends": None,
        "grid_yaws": 3,
        "cover_samples": 32,
        "n_hop": 2,
        "hop_directions": 2,
        "hop_steps": (0.2, 0.45),
    }

    def __init__(self, scene, **settings) -> None:
        unknown = sorted(set(settings) - set(self.DEFAULTS))
        if unknown:
            raise TypeError(f"SilhouetteSolver has no setting {', '.join(map(repr, unknown))}")
        o = {**self.DEFAULTS, **settings}
        self.scene = scene
        self.n = scene.arm.n_segments
        self._nq = self.n + 2
        #: the scene's pixel scales (every pixel threshold is a multiple of these)
        self.scales = scene_scales(scene)
        self._set_search(o)
        self._build_model(o)
        self._build_cover_tests()
        self._build_table()

    # ------------------------------------------------------------------ set-up

    def _set_search(self, o) -> None:
        """Check and store the settings of the solves and of the cold search."""
        if o["n_samples"] < 4:
            raise ValueError(f"n_samples must be >= 4, got {o['n_samples']}")
        if o["huber_px"] <= 0:
            raise ValueError(f"huber_px must be > 0, got {o['huber_px']}")
        if o["sdf_smooth_px"] < 0:
            raise ValueError(f"sdf_smooth_px must be >= 0, got {o['sdf_smooth_px']}")
        if o["bend_prior"] < 0:
            raise ValueError(f"bend_prior must be >= 0, got {o['bend_prior']}")
        self.huber_px = float(o["huber_px"])
        self.max_iter = int(o["max_iter"])
        self.n_starts = int(o["n_starts"])
        self.n_finish = int(o["n_finish"])
        scale = np.asarray(o["sigma_scale"], dtype=float)
        if scale.ndim == 1 and scale.size != self._nq:
            scale = np.full(self._nq, float(np.median(scale)))
        self.sigma_scale = np.broadcast_to(scale, (self._nq,)).copy()
        self.cover_margin_px = float(o["cover_margin_px"])
        r_px = self.scales.straight_radius_px
        arm = self.scene.arm
        rescan = o["rescan_bends"]
        if rescan is None:
            rescan = (-0.371 * arm.bend_limit, 0.371 * arm.bend_limit)
        self.rescan_bends = tuple(float(b) for b in rescan)
        self.skip_grid_px = float(0.025 * r_px if o["skip_grid_px"] is None else o["skip_grid_px"])
        self.exact_cover = bool(o["exact_cover"])
        self.select_ratio = float(o["select_ratio"])
        self.render_margin = float(o["render_margin"])
        self.edge_slack = float(o["edge_slack"])
        self.inactive_charge = float(o["inactive_charge"])
        self.n_escalate = int(o["n_escalate"])
        self.escalate_misfit = float(o["escalate_misfit"])
        self.escalate_outline = float(o["escalate_outline"])
        self.escalate_rounds = int(o["escalate_rounds"])
        self.step_tol = float(o["step_tol"])
        self.cost_rtol = float(o["cost_rtol"])
        self.grid_first = bool(o["grid_first"])
        self.skip_skeleton_px = float(0.05 * r_px if o["skip_skeleton_px"] is None else o["skip_skeleton_px"])
        pad = o["pad_px"]
        self.pad_px = int(np.clip(2.0 * r_px, 16, 128)) if pad is None else int(pad)
        if self.pad_px < 2:
            raise ValueError(f"pad_px must be >= 2, got {self.pad_px}")
        distal = o["grid_distal_bends"]
        self._grid_cells = (
            int(o["grid_rolls"]),
            int(o["grid_first_bends"]),
            int((7 if self.n == 2 else 5) if distal is None else distal),
            int(o["grid_yaws"]),
        )
        self.cover_samples = int(o["cover_samples"])
        self.n_hop = int(o["n_hop"])
        self.hop_directions = int(o["hop_directions"])
        self.hop_steps = tuple(float(t) for t in o["hop_steps"])
        if min(self._grid_cells) < 1:
            raise ValueError(f"grid cells must be >= 1, got {self._grid_cells}")
        self.sdf_smooth_px = float(o["sdf_smooth_px"])
        self.bend_prior = float(o["bend_prior"])
        self.lower = np.array([-arm.bend_limit] * self.n + [-arm.yaw_limit, -np.inf])
        self.upper = np.array([arm.bend_limit] * self.n + [arm.yaw_limit, np.inf])
        #: (G, n + 2) the coarse grid of cold starts
        self.grid = self._start_grid()

    def _build_model(self, o) -> None:
        """Compile the silhouette model (one pose and the grid's batch) and its evaluators."""
        self.model = build_silhouette_model(self.scene, n_samples=o["n_samples"], n_batch=_BATCH)
        M = self.model.n_samples
        #: (3 M + 1,) weights of the residuals: centres, left and right edges, the tip cap
        self.weights = np.concatenate([np.full(M, o["centre_weight"]), np.ones(2 * M), [o["cap_weight"]]])
        self._w = self.weights
        self._buffers = []
        self._samples_of = []
        self._compared = None  # (q, cost, misfit) of the solutions a cold search compares
        self._renders = []  # (pose bytes, coarse render) of the last poses rendered
        self._evaluate = self._make_evaluator(self.model.silhouette)
        self._evaluate_batch = self._make_batch_evaluator()
        H, W = self.scene.camera.shape
        self._W, self._H = W, H
        #: points whose normalised squared radius exceeds this are gated out (the lens model ends)
        self.r2_max = 0.95 * self.scene.camera.max_valid_radius() ** 2

    def _build_cover_tests(self) -> None:
        """The disc rims of the exact self-occlusion test and the ring each point is tested on."""
        M = self.model.n_samples
        # the backbone sample of each point (its neighbouring capsules do not hide it)
        self._own = np.concatenate([np.arange(M)] * 3 + [[M - 1]]).astype(np.int64)
        a = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
        self._ring_u = np.cos(a) * (self.cover_margin_px + 1.0)
        self._ring_v = np.sin(a) * (self.cover_margin_px + 1.0)
        rims, self._n_disc = build_rim_model(self.scene, n_rim=16, step_mm=1.0)
        self._evaluate_rims = self._make_evaluator(rims)
        self._r2_rims = (0.98 * self.scene.camera.max_valid_radius()) ** 2

    @property
    def cover_ring(self) -> np.ndarray:
        """(8, 2) offsets (px) of the ring of pixel centres an edge point is tested on."""
        return np.column_stack([self._ring_u, self._ring_v])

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
        """``(G, n + 2)`` the start table's poses: cell centres over the limits' whole pose space.

        The first bend covers ``(0, bend_limit]`` only: with the roll over the whole circle that
        is every shape (SPEC section 3's canonical form). Rows run roll-major, then the bends
        and the yaw, so neighbouring rows are neighbouring poses.
        """
        n_roll, n_first, n_distal, n_yaw = self._grid_cells
        arm = self.scene.arm
        B, Y = arm.bend_limit, arm.yaw_limit
        rolls = np.linspace(-np.pi, np.pi, n_roll, endpoint=False)
        first = B * (np.arange(n_first) + 0.5) / n_first
        distal = B * (2.0 * np.arange(n_distal) + 1.0 - n_distal) / n_distal
        yaws = Y * (2.0 * np.arange(n_yaw) + 1.0 - n_yaw) / n_yaw
        axes = [rolls, first] + [distal] * (self.n - 1) + [yaws]
        mesh = np.meshgrid(*axes, indexing="ij")
        cols = [m.ravel() for m in mesh]
        return np.column_stack([*cols[1:], cols[0]])

    def _table_key(self) -> str:
        sc, cam = self.scene, self.scene.camera
        arm = sc.arm
        arm_v = np.array(
            [arm.proximal_length, arm.tip_length, arm.radius, arm.bend_limit, arm.yaw_limit, *arm.segment_lengths]
        )
        parts = [np.asarray(cam.K, float), np.asarray(cam.dist, float), np.array([cam.width, cam.height], float)]
        parts += [np.asarray(sc.T_cam_robot, float), arm_v, self.grid, np.asarray(self.weights, float)]
        parts += [np.array([self.model.n_samples, self.pad_px, self.cover_margin_px], float)]
        return cache_key(*(p.tobytes() for p in parts), versions=(_TABLE_VERSION,))

    def _build_table(self) -> None:
        """The start table: the grid's projected points and cover flags (once per scene, cached).

        Per frame only the distance look-ups remain (:func:`~poseflex_classic.flex.fit._kernel.table_costs`).
        The arrays are kept in the user's private cache (:mod:`poseflex_classic._cache`) as
        ``.npy`` files loaded without pickle; a file there that is not the user's own, or does
        not have the table's shape, is computed again.
        """
        G, P, M = len(self.grid), self.model.n_points, self.model.n_samples
        shapes = {
            "uv": ((2 * P, G), np.float64),
            "half": ((M, G), np.float64),
            "add": ((P, G), np.float64),
            "flags": ((P, G), np.uint8),
        }
        folder = cache_dir("fit-tables")
        key = self._table_key()
        paths = {k: folder / f"{key}_{k}.npy" for k in shapes} if folder is not None else {}
        table = {}
        if paths and all(trusted_file(p) for p in paths.values()):
            try:
                table = {k: np.load(paths[k], allow_pickle=False) for k in shapes}
            except (OSError, ValueError):
                table = {}
            if any(table[k].shape != shp or table[k].dtype != dt for k, (shp, dt) in shapes.items() if k in table):
                table = {}
        if not table:
            uv = np.empty((2 * P, G))
            half = np.empty((M, G))
            for k in range(0, G, _BATCH):
                chunk = self.grid[k : k + _BATCH]
                m = len(chunk)
                if m < _BATCH:
                    chunk = np.vstack([chunk, np.repeat(chunk[-1:], _BATCH - m, axis=0)])
                u, h = self._evaluate_batch(chunk)
                uv[:, k : k + m] = u[:, :m]
                half[:, k : k + m] = h[:, :m]
            add, flags = _k.table_flags(uv, half, self._W, self._H, float(self.pad_px), self.cover_margin_px)
            table = {"uv": uv, "half": half, "add": add, "flags": flags}
            for k, p in paths.items():
                part = p.with_name(f".{p.name}.{os.getpid()}.part")
                try:
                    with open(part, "wb") as fh:
                        np.save(fh, table[k], allow_pickle=False)
                    os.replace(part, p)
                except OSError as exc:
                    warnings.warn(f"fit: cannot cache the start table in {folder}: {exc}", RuntimeWarning, stacklevel=2)
                    break
        self._table = tuple(np.ascontiguousarray(table[k]) for k in ("uv", "add", "flags"))
        half = table["half"]
        # the cover term's tube: a part next to the lens (a half-width beyond half the image)
        # covers the mask from out of the view, as in cover_cost
        self._table_half = np.ascontiguousarray(np.where(half < 0.5 * min(self._W, self._H), half, -1e9))

    def table_costs(self, sdf, *, far_px: float | None = None) -> np.ndarray:
        """``(G,)`` costs of the start table's poses (:attr:`grid`) on ``sdf``, from the table's
        cached points.

        With ``far_px=0`` these are what :meth:`score_poses` gives. By default (None: half of
        ``pad_px``) a point beyond the image's margin costs as a residual of ``pad_px / 2``, as
        if it lay just beyond the margin: otherwise a pose that leaves the view (every point
        charged only ``huber_px^2 / 2``) would rank above every pose in it.
        """
        uv, add, flags = self._table
        far = 0.5 * self.pad_px if far_px is None else float(far_px)
        return _k.table_costs(uv, add, flags, sdf, self._w, self.huber_px, float(self.pad_px), far)

    def table_scores(self, sdf, obs=None) -> np.ndarray:
        """``(G,)`` the start table's ranking scores: :meth:`table_costs` plus, with the mask
        ``obs``, the cost of the mask's pixels the pose's tube leaves uncovered
        (:func:`~poseflex_classic.flex.fit._kernel.table_cover_costs` on ``cover_samples``
        pixels spread over the mask, each weighing ``2 n_samples / cover_samples``, as much in
        all as the outline's edge points)."""
        costs = self.table_costs(sdf)
        if obs is None or self.cover_samples <= 0:
            return costs
        samples, w = self._mask_samples(sdf)
        if samples is None:
            return costs
        return costs + _k.table_cover_costs(self._table[0], self._table_half, samples, w, self.huber_px)

    def _mask_samples(self, sdf):
        """``cover_samples`` pixels spread over the mask of distance image ``sdf`` (its pixels
        inside, in row order) and the weight of each (``2 n_samples / K``); ``(None, 0)``
        without any. Kept for the last distance images seen (a frame's are reused many times)."""
        for ref, out in self._samples_of:
            if ref is sdf:
                return out
        out = (None, 0.0)
        if self.cover_samples > 0:
            p = self.pad_px
            v, u = np.nonzero(sdf[p : p + self._H, p : p + self._W] < 0)
            if len(u):
                idx = np.linspace(0, len(u) - 1, min(self.cover_samples, len(u))).round().astype(np.int64)
                out = (np.column_stack([u[idx], v[idx]]).astype(np.float64), 2.0 * self.model.n_samples / len(idx))
        self._samples_of = [(sdf, out), *self._samples_of[:2]]
        return out

    def cover_cost(self, x, sdf) -> float:
        """The mask's part of a solution's cost: the Huber cost of how far each of the mask's
        ``cover_samples`` pixels (:meth:`table_scores`' samples, of ``sdf``'s mask) lies outside
        the tube of the model's packed output ``x``, beyond a tolerance of the projected radius
        (the capsules around the backbone miss parts of a foreshortened tube's outline by up to
        about that: 0 for a right pose, hundreds for one that leaves the mask's pieces
        uncovered); 0 when ``cover_samples`` is 0.

        The outline residuals alone do not see the mask's area: a pose turned out of the view
        pays only the fixed charge of its inactive points, which on a noisy outline is less
        than the right pose's residuals cost.
        """
        samples, w = self._mask_samples(sdf)
        if samples is None:
            return 0.0
        P, M, nq = self.model.n_points, self.model.n_samples, self._nq
        uv = np.ascontiguousarray(x[: 2 * P]).reshape(-1, 1)
        half = self._half(x)
        # only the tube's parts the lens projects cover: a part next to the camera (a
        # half-width beyond half the image) or beyond the lens's valid radius would cover the
        # mask from out of the view; a part just beyond the image's edge covers its rim
        o_r2 = 2 * P + 2 * P * nq + M + M * nq
        r2, z = x[o_r2 : o_r2 + M], x[o_r2 + P : o_r2 + P + M]
        seen = (z > 0.5) & (r2 < self.r2_max) & (half < 0.5 * min(self._W, self._H))
        half = np.where(seen, _COVER_GROW * half, -1e9).reshape(-1, 1)
        tol = self.scales.straight_radius_px  # the capsules' misses of the tube's own outline
        return float(_k.table_cover_costs(uv, half, samples, w, self.huber_px, tol)[0])

    # ------------------------------------------------------------------ residuals

    def _covered_capsules(self, x):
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

        The capsule test of :meth:`_covered_capsules` is kept for the backbone centres (whose residual
        needs the half-width along the axis). For the edge points and the tip cap it misses
        where the tube is foreshortened (the arm bending away from or toward the camera): the
        distal edge points then lie well inside the silhouette of nearer parts and must only be
        inside the mask. Here an edge point is hidden when every pixel centre on a ring of
        radius ``cover_margin_px + 1`` around it lies in the model's silhouette at the pose: the
        union of the convex hulls of consecutive disc rims (1 mm apart, 16 points each, the
        pieces :func:`poseflex_classic.flex.sim.render.render_mask_coarse` fills), tested in
        :func:`poseflex_classic.flex.fit._kernel.hull_cover` (about 0.15 ms with the rims), grown by
        ``HULL_TOL_PX``. It agrees with the ring test on that mask rendered with the same growth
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
            HULL_TOL_PX,
            _NEAR_MM,
            self._r2_rims,
        )

    def _residuals(self, q, sdf, covered=None, x=None):
        """Residuals, Jacobian, active flags, the covered flags used and the model's output ``x``
        at ``q`` (evaluated unless given)."""
        if x is None:
            x = self._evaluate(q)
        if covered is None:
            covered = self._covered_exact(q, x) if self.exact_cover else self._covered_capsules(x)
        res, J, act = _k.residuals(
            x,
            self._nq,
            self.model.n_samples,
            sdf,
            covered,
            self._W,
            self._H,
            float(self.pad_px),
            self.r2_max,
            self.edge_slack,
        )
        return res, J, act, covered, x

    def _cost(self, res, act):
        """Huber cost over the active points, plus a fixed charge per inactive point."""
        cost = _k.huber_cost(res, act, self._w, self.huber_px)
        if self.inactive_charge != 1.0:
            cost -= (1.0 - self.inactive_charge) * 0.5 * self.huber_px**2 * float(np.sum(self._w * (1.0 - act)))
        return cost

    def score_poses(self, Q, sdf) -> np.ndarray:
        """Costs of many poses ``Q (N, n + 2)`` on ``sdf`` in batched calls, without solving.

        Cheaper than the residuals: capsule cover for every point, only the image's margin gating.
        """
        B = self.model.n_batch
        costs = np.empty(len(Q))
        for k in range(0, len(Q), B):
            chunk = Q[k : k + B]
            m = len(chunk)
            if m < B:
                chunk = np.vstack([chunk, np.repeat(chunk[-1:], B - m, axis=0)])
            uvf, half = self._evaluate_batch(chunk)
            cost = _k.batch_costs(
                uvf, half, sdf, self._w, self.huber_px, self._W, self._H, float(self.pad_px), self.cover_margin_px
            )
            costs[k : k + m] = cost[:m]
        return costs

    # ------------------------------------------------------------------ solver

    def _prior(self, q):
        """The bends' prior term toward straight: its cost and gradient (bends only)."""
        d = q[: self.n]
        return 0.5 * self.bend_prior * float(d @ d), self.bend_prior * d

    def solve(self, q0, sdf, *, max_iter: int | None = None, prior: bool = False) -> FitSolution:
        """Bounded Levenberg-Marquardt on the Huber cost from the start ``q0`` (a warm solve).

        Parameters
        ----------
        q0 : (n + 2,) array_like
            The start (clipped to the pose limits).
        sdf : (H + 2 pad_px, W + 2 pad_px) float32 ndarray
            A distance image (:meth:`distance_image`, :meth:`local_distance_image`).
        max_iter : int, optional
            Iterations per pass (``max_iter`` of the solver; :data:`SHORT_ITER` for a short run).
        prior : bool
            Include the bends' prior (below).

        Returns
        -------
        FitSolution
            Without ``sigma`` (:meth:`with_sigma` adds it).

        Notes
        -----
        With ``prior`` (and ``bend_prior > 0``), the cost includes the bends' prior
        ``bend_prior / 2 |bends|^2`` (rad): a bend the mask does not show then goes straight
        instead of staying where the solve started. The residuals and the Jacobian are the
        data's alone.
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
        # the steps do not change which mask pixels the tube covers much; the solution's cost
        # counts them (a pose turned out of the view must not win on a noisy outline)
        return self._solution(q, cost + self.cover_cost(x, sdf), res, J, act, it)

    def _solution(self, q, cost, res, J, act, iterations) -> FitSolution:
        """A :class:`FitSolution` of a solve's end state (its RMS residual computed here)."""
        with np.errstate(invalid="ignore", divide="ignore"):  # nothing active: a NaN RMS
            rms = float(np.sqrt(np.sum(act * self._w * res**2) / np.sum(act * self._w)))
        status = OK if np.all(np.isfinite(q)) and np.isfinite(cost) else solver_failed("non-finite")
        return FitSolution(q, cost, rms, iterations, res, J, act, status)

    # ------------------------------------------------------------------ public

    def evaluate(self, q) -> np.ndarray:
        """The compiled model's packed output at pose ``q`` (:meth:`SilhouetteModel.unpack` splits it).

        The array is the solver's own buffer's copy; it stays valid after the next call.
        """
        return self._evaluate(np.asarray(q, dtype=float))

    def covered(self, q, *, exact: bool | None = None) -> np.ndarray:
        """``(3 M + 1,)`` flags of the points the model's own tube hides at pose ``q``.

        ``exact`` (default: the solver's ``exact_cover``) tests the edge points and the tip cap
        against the model's silhouette; otherwise every point is tested against capsules.
        """
        q = np.asarray(q, dtype=float)
        x = self._evaluate(q)
        exact = self.exact_cover if exact is None else exact
        return self._covered_exact(q, x) if exact else self._covered_capsules(x)

    def residuals(self, q, sdf, *, covered=None) -> Residuals:
        """The residuals of pose ``q`` on the distance image ``sdf`` (``covered`` decided at ``q``
        unless given)."""
        res, J, act, cov, x = self._residuals(np.asarray(q, dtype=float), sdf, covered)
        return Residuals(res, J, act, cov, x)

    def cost(self, res, act) -> float:
        """Huber cost of residuals ``res`` over the active ones ``act``, plus a fixed charge
        ``huber_px^2 / 2`` (weighted) per inactive point."""
        return self._cost(res, act)

    def distance_image(self, obs) -> np.ndarray:
        """The whole padded distance image of the cleaned mask ``obs``, unsmoothed: what the
        cold search scores (poses far from the mask too)."""
        return mask_signed_distance(obs, pad=self.pad_px)

    def local_distance_image(self, obs) -> np.ndarray:
        """The distance image of ``obs`` cropped to the mask and smoothed (``sdf_smooth_px``):
        exact near the mask, where a warm solve stays."""
        margin = max(4, round(self.scales.straight_radius_px))
        return signed_distance_crop(obs, pad=self.pad_px, margin=margin, smooth_px=self.sdf_smooth_px)

    def refine(self, sol: FitSolution, sdf) -> FitSolution:
        """A full solve from the end of ``sol`` (a short run), or ``sol`` when that is not cheaper."""
        fin = self.solve(sol.q, sdf)
        return fin if fin.cost <= sol.cost else sol

    def short_runs(self, starts: Iterable, sdf) -> list[FitSolution]:
        """A short run (:data:`SHORT_ITER` iterations) from every start."""
        return [self.solve(s, sdf, max_iter=SHORT_ITER) for s in starts]

    def grid_starts(self, sdf, k: int, *, avoid: Sequence = (), obs=None) -> list[np.ndarray]:
        """The ``k`` best distinct poses of the start table on ``sdf`` (:meth:`table_scores`, with
        the mask ``obs`` when given), best first, none within 0.5 rad (every parameter) of
        another or of a pose of ``avoid``."""
        picked = []
        for j in self._ranked_table(sdf, obs):
            g = self.grid[j]
            if any(_close(g, p) for p in (*picked, *avoid)):
                continue
            picked.append(g)
            if len(picked) >= k:
                break
        return picked

    def _ranked_table(self, sdf, obs=None) -> Iterator[int]:
        """The start table's rows in the order of :meth:`table_scores`, the cover term computed
        only for the rows that come up.

        The cover term is never negative, so a row's outline cost (:meth:`table_costs`) bounds
        its score from below: rows are taken in the order of that bound, ``_COVER_CHUNK`` at a
        time, and a row is yielded once its score is below every bound not yet taken (the same
        order as sorting every score; the first few rows' covers cost a small part of all).
        """
        costs = self.table_costs(sdf)
        order = np.argsort(costs, kind="stable")
        samples, w = (None, 0.0) if obs is None else self._mask_samples(sdf)
        if samples is None:
            yield from (int(j) for j in order)
            return
        uv, half = self._table[0], self._table_half
        heap: list = []
        pos = 0
        while pos < len(order) or heap:
            if pos < len(order) and (not heap or heap[0][0] > costs[order[pos]]):
                rows = order[pos : pos + _COVER_CHUNK]
                pos += len(rows)
                cover = _k.table_cover_costs(uv[:, rows], half[:, rows], samples, w, self.huber_px)
                for j, sc in zip(rows, costs[rows] + cover, strict=True):
                    heapq.heappush(heap, (float(sc), int(j)))
                continue
            yield heapq.heappop(heap)[1]

    def refine_distinct(self, runs: Iterable[FitSolution], sdf, n: int | None = None) -> list[FitSolution]:
        """The ``n`` (default ``n_finish``) best distinct short runs, each refined fully.

        All are compared by the same cost afterwards: a start that is best after a short run
        can stall in a flat valley short of the minimum.
        """
        n = self.n_finish if n is None else n
        finished = []
        for r in sorted(runs, key=lambda r: r.cost):
            if any(_close(r.q, f.q, 0.05) for f in finished):
                continue
            finished.append(self.refine(r, sdf))
            if len(finished) >= n:
                break
        return finished

    def cold_search(self, obs, *, extra_starts: Callable[[], list] | None = None, sdf=None) -> FitSolution:
        """The cold search on the mask's distance image, its pick polished on the smoothed one.

        Parameters
        ----------
        obs : (H, W) bool ndarray
            The cleaned observed mask (:func:`~poseflex_classic.flex.mask.clean_mask`).
        extra_starts : callable, optional
            Returns further starts (``(n + 2,)`` arrays; the skeleton estimator's, say); called
            only when the search needs them (see ``grid_first``).
        sdf : ndarray, optional
            ``obs``'s :meth:`distance_image`, when the caller has it already.

        Returns
        -------
        FitSolution
            The pick; ``misfit`` is set when the rendered masks decided it.

        The search (grid, extra starts, rescans, escalation, then the hops along the pick's
        weakest directions, :meth:`_hop`, on every frame) was tuned on the unsmoothed image,
        and smoothing changes which basins its short runs reach; the final solve from its pick
        on the smoothed image (:func:`~poseflex_classic.flex.mask.smooth_distance`, the mask's box
        grown by ``pad_px``) takes the pose to the bottom of its valley. That solve also carries
        the bends' prior (``bend_prior``); with neither smoothing nor prior the pick is returned
        as it is.
        """
        sdf = self.distance_image(obs) if sdf is None else sdf
        self._compared = []
        try:
            pick = self._hop_select(self._cold(sdf, obs, extra_starts or list), sdf, obs)
            rivals = []
            for q, cost, misfit in self._compared:
                if not _close(q, pick.q, 0.02) and not any(_close(q, r[0], 0.02) for r in rivals):
                    rivals.append((q, cost, misfit))
        finally:
            self._compared = None
        pick = dataclasses.replace(pick, rivals=tuple(rivals))
        found = _mask_box(obs, 0)
        if found is None or (self.sdf_smooth_px <= 0 and self.bend_prior <= 0):
            return pick
        _, (r0, r1, c0, c1) = found
        box = (r0, r1 + 1 + 2 * self.pad_px, c0, c1 + 1 + 2 * self.pad_px)  # in the padded image
        fin = self.solve(pick.q, smooth_distance(sdf, self.sdf_smooth_px, box), prior=True)
        return dataclasses.replace(fin, rivals=pick.rivals) if np.isfinite(fin.cost) else pick

    def _cold(self, sdf, obs, extra_starts) -> FitSolution:
        """Best solution from the coarse grid, the extra starts and the bend rescan.

        The distinct basins whose outline costs are close are told apart by their rendered
        masks against ``obs``. When the pick's rendered mask still misses more than
        ``escalate_misfit`` of the mask's area (every start fell into a wrong basin, usually a
        roll a quarter turn off), the next ``n_escalate`` grid starts are tried as well.
        """
        starts = None
        if self.grid_first:
            # the grid's starts first: when their best fits well, the extra starts are not needed
            starts = self.grid_starts(sdf, self.n_starts + self.n_escalate, obs=obs)
            finished = self.refine_distinct(self.short_runs(starts[: self.n_starts], sdf), sdf)
            if min(finished, key=lambda r: r.cost).rms_px >= self.skip_skeleton_px:
                finished += self.refine_distinct(self.short_runs(extra_starts(), sdf), sdf)
        else:
            # the extra starts first: when their best fits well, the grid is not needed
            sk_runs = self.short_runs(extra_starts(), sdf)
            finished = []
            if sk_runs:
                fin = self.refine(min(sk_runs, key=lambda r: r.cost), sdf)
                if fin.rms_px < self.skip_grid_px:
                    finished = [fin]
            if not finished:
                starts = self.grid_starts(sdf, self.n_starts + self.n_escalate, obs=obs)
                finished = self.refine_distinct(sk_runs + self.short_runs(starts[: self.n_starts], sdf), sdf)
        best = min(finished, key=lambda r: r.cost)
        pick = self._select(finished + self._rescan_bends(best, sdf), obs)
        if self.n_escalate <= 0:
            return pick
        limit = min(self.escalate_misfit * obs.sum(), self.escalate_outline * boundary_pixels(obs))
        poor = self.scales.straight_radius_px**2 + 0.05 * boundary_pixels(obs)  # judge()'s poor-fit limit
        tried = [] if starts is None else list(starts[: self.n_starts])
        more = None if starts is None else starts[self.n_starts :]
        for _round in range(max(self.escalate_rounds, 1)):
            misfit = self.pixel_misfit(pick.q, obs) if pick.misfit is None else pick.misfit
            pick = dataclasses.replace(pick, misfit=misfit)
            if misfit <= limit:
                return pick
            if more is None:
                more = self.grid_starts(sdf, self.n_escalate, avoid=[*tried, pick.q], obs=obs)
            if not more:
                return pick
            tried += list(more)
            runs = self.short_runs(more, sdf)
            more = None
            extra = self.refine_distinct([r for r in runs if not _close(r.q, pick.q, 0.05)], sdf)
            if not extra:
                continue
            best = min(extra, key=lambda r: r.cost)
            # a pick whose render misses whole pieces of arm (beyond the noise band): the rendered
            # masks judge, not the outline cost; otherwise (a noisy outline) the cost must be near
            band = 1.5 + 2.0 * (pick.rms_px if np.isfinite(pick.rms_px) else 0.0)
            gross = self.far_misfit(pick.q, obs, sdf, band) > 0.25 * poor
            cands = [pick, *extra, *self._rescan_bends(best, sdf)]
            pick = self._select(cands, obs, ratio=np.inf if gross else None)
        return pick

    def _hop_select(self, pick: FitSolution, sdf, obs) -> FitSolution:
        """``pick``, or a solution of another valley along its weakest directions (:meth:`_hop`)
        that :meth:`_select` prefers."""
        hops = self._hop(pick, sdf)
        if not hops:
            return pick
        return self._select([pick, *hops], obs)

    def _hop(self, sol: FitSolution, sdf) -> list[FitSolution]:
        """Solutions from starts along ``sol``'s weakest directions of curvature.

        Where two bends (or a bend and the yaw) trade off, the outline's cost has a long, flat
        valley with separate dips along it, each narrow across it; the solves of the search stop
        in the first one they reach. Along each of the ``hop_directions`` eigenvectors of the
        Gauss-Newton curvature with the least curvature (bends and yaw), short runs start
        ``hop_steps`` (rad) either way; the ``n_hop`` best distinct ones are finished.
        """
        if self.n_hop <= 0 or self.hop_directions <= 0 or sol.jacobian is None:
            return []
        k = self._nq - 1
        _, A = self._bend_yaw_curvature(sol)
        if not np.all(np.isfinite(A)):
            return []
        _, V = np.linalg.eigh(A)
        q = np.asarray(sol.q, dtype=float)
        starts = []
        for d in range(min(self.hop_directions, k)):
            v = np.zeros(self._nq)
            v[:k] = V[:, d]
            for t in self.hop_steps:
                starts += [np.clip(q + t * v, self.lower, self.upper), np.clip(q - t * v, self.lower, self.upper)]
        runs = [r for r in self.short_runs(starts, sdf) if not _close(r.q, q, 0.05)]
        return self.refine_distinct(runs, sdf, self.n_hop)

    def _rescan_bends(self, best: FitSolution, sdf) -> list[FitSolution]:
        """Solutions with the distal bends restarted from a few values across their range.

        Along a distal bend the cost has separate basins (the bend toward or away from the
        camera, and folds where part of the arm hides behind the root): from the best
        solution, short runs start at ``rescan_bends`` (and at the bend's negative), the rest
        kept; the ``n_finish`` best distinct ones whose cost is within ``select_ratio`` of the
        best are finished and returned (see :meth:`_select`).
        """
        if self.n < 2 or not self.rescan_bends:
            return []
        starts = []
        for j in range(1, self.n):
            for b0 in (*self.rescan_bends, -best.q[j]):
                if abs(b0 - best.q[j]) < 0.2:
                    continue
                q = best.q.copy()
                q[j] = b0
                starts.append(q)
        runs = sorted(self.short_runs(starts, sdf), key=lambda r: r.cost)
        out = []
        for r in runs:
            if r.cost > self.select_ratio * best.cost or len(out) >= self.n_finish:
                break
            if _close(r.q, best.q, 0.05) or any(_close(r.q, f.q, 0.05) for f in out):
                continue
            out.append(self.refine(r, sdf))
        return out

    def _select(self, cands: list[FitSolution], obs, ratio: float | None = None) -> FitSolution:
        """The candidate whose rendered mask matches ``obs`` best, among those whose outline cost
        is within ``select_ratio`` of the lowest, with its ``misfit`` (None when there was no
        choice).

        The outline residuals leave distinct basins with near-equal costs (a distal bend toward
        or away from the camera changes the outline by a pixel or two); the rendered mask tells
        them apart, since it also counts the area the outline points do not sample.
        """
        c0 = min(c.cost for c in cands)
        ratio = self.select_ratio if ratio is None else ratio
        distinct = _distinct([c for c in cands if c.cost <= ratio * c0])
        if obs is None:
            return dataclasses.replace(distinct[0], misfit=None)
        if len(distinct) == 1:
            pick = distinct[0]
        else:
            scores = [self._misfit_of(c, obs) for c in distinct]
            self._compare(distinct, scores)
            k = int(np.argmin(scores))
            pick = dataclasses.replace(distinct[k], misfit=scores[k])
        return self._render_override(pick, cands, obs)

    def _compare(self, sols, misfits) -> None:
        """Note solutions whose rendered masks were compared (a cold search's rivals)."""
        if getattr(self, "_compared", None) is not None:
            self._compared.extend((np.array(c.q, dtype=float), float(c.cost), float(m)) for c, m in zip(sols, misfits, strict=True))

    def _render_override(self, pick: FitSolution, cands: list[FitSolution], obs) -> FitSolution:
        """``pick``, or the candidate beyond the cost ratio whose rendered mask explains ``obs``
        better by more than ``render_margin`` outline pixels (:func:`boundary_pixels`).

        The outline cost can prefer a wrong pose whose render differs from the mask several
        times more than the right one's (a tube's side lying along the outline of another part):
        the rendered mask is the direct test, the outline cost only the precise one near it.
        """
        if self.render_margin <= 0:
            return pick
        others = [c for c in cands if not _close(c.q, pick.q, 0.02)]
        if not others:
            return pick
        margin = self.render_margin * boundary_pixels(obs)
        m_pick = self._misfit_of(pick, obs)
        pick = dataclasses.replace(pick, misfit=m_pick)
        if m_pick <= 2.0 * margin:
            # a right pose's render misses about a quarter of the outline's pixels (its edge
            # sampled at 2x): no candidate can then beat this one by the margin
            return pick
        distinct = _distinct(others)
        scores = [self._misfit_of(c, obs) for c in distinct]
        self._compare([pick, *distinct], [m_pick, *scores])
        k = int(np.argmin(scores))
        if scores[k] < m_pick - margin:
            return dataclasses.replace(distinct[k], misfit=scores[k])
        return pick

    def _misfit_of(self, sol: FitSolution, obs) -> float:
        """``sol``'s :meth:`pixel_misfit` on ``obs``, unless the search already computed it."""
        return self.pixel_misfit(sol.q, obs) if sol.misfit is None else sol.misfit

    def _coverage(self, q):
        """The coarse render of pose ``q`` (:func:`~poseflex_classic.flex.sim.render.render_coverage_box`
        at 2x sampling, 24-point rims, 0.5 mm discs); the last few are kept (a frame's pick is
        compared and judged several times)."""
        key = np.asarray(q, dtype=float).tobytes()
        for k, out in self._renders:
            if k == key:
                return out
        out = render_coverage_box(self.scene, q, supersample=2, n_rim=24, step_mm=0.5)
        self._renders = [(key, out), *self._renders[:5]]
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
        small, (v0, v1, u0, u1) = self._coverage(q)
        if small is None:
            return float(np.count_nonzero(obs))
        inside = np.ascontiguousarray(obs[v0:v1, u0:u1]).view(np.uint8)
        diff = cv2.sumElems(cv2.absdiff(small, inside * np.uint8(255)))[0]
        return diff / 255.0 + float(np.count_nonzero(obs) - np.count_nonzero(inside))

    def far_misfit(self, q, obs, sdf, band_px: float) -> float:
        """Pixels where the mask rendered at ``q`` and ``obs`` disagree farther than ``band_px``
        from ``obs``'s outline (``sdf`` its :meth:`distance_image`): boundary noise moves the
        outline by a pixel or two, a wrong pose leaves or adds whole pieces of arm."""
        obs = np.asarray(obs, dtype=bool)
        p = self.pad_px
        far = np.abs(sdf[p : p + obs.shape[0], p : p + obs.shape[1]]) > band_px
        small, (v0, v1, u0, u1) = self._coverage(q)
        if small is None:
            return float(np.count_nonzero(obs & far))
        diff = (small >= 128) != obs[v0:v1, u0:u1]
        inside = int(np.count_nonzero(obs[v0:v1, u0:u1] & far[v0:v1, u0:u1]))
        return float(np.count_nonzero(diff & far[v0:v1, u0:u1]) + np.count_nonzero(obs & far) - inside)

    def sigma(self, sol: FitSolution) -> np.ndarray:
        """One-sigma per parameter (rad) from the Gauss-Newton curvature at the solution, times
        ``sigma_scale``.

        A parameter the residuals do not constrain (a distal bend whose segment is hidden
        whichever way it bends: its Jacobian column is zero) gets ``inf``; the others come from
        the curvature on the directions that are constrained, so they stay finite.
        """
        res, J, act = sol.residuals, sol.jacobian, sol.active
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

    def judge(
        self,
        sol: FitSolution,
        obs,
        sdf,
        *,
        poor_fit_misfit: float = 1.0,
        probe_sigma: float = 0.03,
        spread_min: float = 0.15,
        n_probe: int = 41,
        rival_tol: float = 0.08,
    ) -> FitJudgement:
        """The row's status and one-sigma for solution ``sol`` of the cleaned mask ``obs``.

        Parameters
        ----------
        sol : FitSolution
            With its sigma (:meth:`with_sigma`) or without (then computed here).
        obs : (H, W) bool ndarray
        sdf : ndarray
            The distance image ``sol`` was solved on (:meth:`distance_image`).
        poor_fit_misfit : float
            ``poor-fit`` when the render and the mask differ, farther than the noise band
            ``1.5 + 2 rms_px`` from the mask's outline (:meth:`far_misfit`), in more pixels than
            this many times ``radius_px^2 + 0.05`` outline pixels (:func:`boundary_pixels`):
            about a tube's diameter of arm added or missing. A right pose's render differs
            from the mask within the band only.
        probe_sigma : float
            A parameter whose sigma exceeds this (rad), or is not finite, is probed: the
            coarse cost (:meth:`score_poses`) over ``n_probe`` values across its whole range,
            the others held; the width ``W`` of the run of values around the solution's whose
            cost stays within the noise of the solution's is the range the mask allows.
        spread_min : float
            A probed range wider than this (rad) makes the row ``uncertain``, with the
            parameter's sigma at least ``W / sqrt(12)``.
        rival_tol : float
            A rival of the cold search (:attr:`FitSolution.rivals`) whose rendered mask differs
            from the observed one in at most ``rival_tol`` times the solution's pixels more (of
            those, less the outline's noise, :func:`outline_roughness`: a noisy outline's
            flipped pixels are missed by every pose alike; at least a tenth of them), and
            whose pose differs in some parameter by more than ``spread_min``, makes the row
            ``uncertain`` with that parameter's sigma at least half the difference (0: off).
        """
        sigma = self.sigma(sol) if sol.sigma is None else np.asarray(sol.sigma, dtype=float)
        std = sigma.copy()
        band = 1.5 + 2.0 * (sol.rms_px if np.isfinite(sol.rms_px) else 0.0)
        misfit = self.far_misfit(sol.q, obs, sdf, band)
        tol = poor_fit_misfit * (self.scales.straight_radius_px**2 + 0.05 * boundary_pixels(obs))
        spread = np.zeros(self._nq)
        loose = False
        probe = [j for j in range(self._nq) if not (np.isfinite(sigma[j]) and sigma[j] <= probe_sigma)]
        if probe:
            q = np.asarray(sol.q, dtype=float)
            rows, spans = [q], []
            for j in probe:
                lo, hi = (self.lower[j], self.upper[j]) if j < self._nq - 1 else (q[j] - np.pi, q[j] + np.pi)
                v = np.linspace(lo, hi, n_probe)
                Q = np.repeat(q[None], n_probe, axis=0)
                Q[:, j] = v
                rows.extend(Q)
                spans.append(v)
            c = self.score_poses(np.array(rows), sdf)
            c0, c = c[0], c[1:].reshape(len(probe), n_probe)
            allow = c0 * 1.2 + 2.0 * self.huber_px**2
            for k, j in enumerate(probe):
                v, ok = spans[k], c[k] <= allow
                i0 = int(np.argmin(np.abs(v - q[j])))
                a = b = i0
                while a > 0 and ok[a - 1]:
                    a -= 1
                while b < n_probe - 1 and ok[b + 1]:
                    b += 1
                step = v[1] - v[0]
                w = float(v[b] - v[a] + step)
                spread[j] = w
                floor = w / math.sqrt(12.0)
                if w > spread_min:
                    loose = True
                    std[j] = max(std[j], floor) if np.isfinite(std[j]) else floor
                elif not np.isfinite(std[j]):
                    std[j] = floor
        # the weakest direction of the curvature: bends that trade off (a distal pair bending
        # against each other) render alike although each alone is seen
        v, sigma_w = self._weak_direction(sol)
        if v is not None and sigma_w > probe_sigma:
            q = np.asarray(sol.q, dtype=float)
            reach = float(self.upper[0] - self.lower[0])
            t = np.linspace(-reach, reach, 2 * n_probe - 1)
            Q = np.clip(q[None] + t[:, None] * v[None], self.lower, self.upper)
            c = self.score_poses(np.vstack([q[None], Q]), sdf)
            ok = c[1:] <= c[0] * 1.05 + 0.5 * self.huber_px**2
            i0 = n_probe - 1
            a = b = i0
            while a > 0 and ok[a - 1]:
                a -= 1
            while b < len(t) - 1 and ok[b + 1]:
                b += 1
            # the coarse cost is blind to what its points do not sample: each end must also
            # render the mask to within a quarter of the poor-fit limit, else it moves halfway in
            for _ in range(3):
                if a == i0 or self.far_misfit(Q[a], obs, sdf, band) <= 0.25 * tol:
                    break
                a = (a + i0) // 2
            for _ in range(3):
                if b == i0 or self.far_misfit(Q[b], obs, sdf, band) <= 0.25 * tol:
                    break
                b = (b + i0 + 1) // 2
            d = np.abs(Q[b] - Q[a]) + np.abs(v) * (t[1] - t[0])  # per parameter, clipped moves
            if float(np.max(d)) > spread_min:
                for j in np.flatnonzero(d > spread_min):
                    loose = True
                    spread[j] = max(spread[j], d[j])
                    std[j] = max(std[j], d[j] / math.sqrt(12.0)) if np.isfinite(std[j]) else d[j] / math.sqrt(12.0)
        # a rival of the cold search whose render explains the mask about as well: the mask
        # does not decide between them, and the sigma spans both (two equal hypotheses a
        # distance d apart: d / 2)
        if sol.rivals and rival_tol > 0:
            m_sol = self.pixel_misfit(sol.q, obs)
            # the pixels a noisy outline flips are missed by every pose alike: not the scale
            excess = max(m_sol - outline_roughness(obs), 0.1 * m_sol)
            q_sol = canonical_array(np.asarray(sol.q, dtype=float)[None])[0]
            for qr, _cost, m_r in sol.rivals:
                if m_r > m_sol + rival_tol * excess:
                    continue
                d = np.abs(canonical_array(np.asarray(qr, dtype=float)[None])[0] - q_sol)
                d[-1] = abs(wrap_angle(d[-1]))
                for j in np.flatnonzero(d > spread_min):
                    loose = True
                    spread[j] = max(spread[j], d[j])
                    std[j] = max(std[j], 0.5 * d[j])
        status = POOR_FIT if misfit > tol else (UNCERTAIN if loose else OK)
        return FitJudgement(status, std, float(misfit), float(tol), spread)

    def _bend_yaw_curvature(self, sol: FitSolution):
        """The Huber weights of ``sol``'s active residuals and the Gauss-Newton curvature they
        give in the bends and the yaw (not the roll): ``(wr (P,), A (n + 1, n + 1))``."""
        res, J, act = sol.residuals, sol.jacobian, sol.active
        c = self.huber_px
        a = np.abs(res)
        wr = self._w * act * np.where(a <= c, 1.0, c / np.maximum(a, 1e-12))
        k = self._nq - 1
        return wr, (J[:, :k] * wr[:, None]).T @ J[:, :k]

    def _weak_direction(self, sol: FitSolution):
        """The unit step (rad) along which the solution's Gauss-Newton curvature is least, in the
        bends and the yaw, and the (scaled) one-sigma along it; ``(None, 0)`` without one."""
        res, act = sol.residuals, sol.active
        k = self._nq - 1  # not the roll: its range is the circle, probed above
        wr, A = self._bend_yaw_curvature(sol)
        if not np.all(np.isfinite(A)):
            return None, 0.0
        lam, V = np.linalg.eigh(A)
        v = np.zeros(self._nq)
        v[:k] = V[:, 0]
        dof = max(act.sum() - self._nq, 1.0)
        s2 = float(np.sum(wr * res**2) / dof)
        sig = math.sqrt(s2 / lam[0]) if lam[0] > 1e-12 * max(lam[-1], 1e-300) else math.inf
        return v, float(np.median(self.sigma_scale)) * sig

    def with_sigma(self, sol: FitSolution) -> FitSolution:
        """``sol`` with its :attr:`~FitSolution.sigma` (:meth:`sigma`)."""
        return dataclasses.replace(sol, sigma=self.sigma(sol))
