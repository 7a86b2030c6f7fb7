"""How much a fitted pose can be trusted: the values the mask allows, and the render check.

SPEC section 5 asks each row for an honest status and sigma. Two tests, both on the fitted pose:

1. **The values the mask allows** (:func:`allowed_widths`). Each parameter in turn is swept over
   its whole joint range (the others held at the fit) and every value whose tube cost stays within
   ``tol`` of the fit's is one the outline cannot tell apart from it: a distal segment hidden
   behind the proximal one, the roll of a nearly straight arm, a bend mirrored along the line of
   sight. The span ``W`` of the run of those values around the fit (on the circle for the
   roll) gives the sigma floor
   ``W / sqrt(12)``, the standard deviation of a uniform spread over ``W``.
2. **The render check** (:func:`render_misfit`). The fitted pose rendered as a mask
   (:func:`poseflex_classic.flex.sim.render.render_mask_coarse`) is compared with the observed one:
   the pixels where they differ, per pixel of the observed outline, is the mean boundary offset.
   Rendering and quantisation flip a few per cent of the boundary pixels; a pose in the right
   basin misses by a fraction of a pixel; a wrong answer by many. On damaged masks the two
   directions differ (:func:`render_split`): boundary noise moves the outline both ways by about
   its amplitude, while an occluder only removes arm pixels, so mask pixels outside the render
   are evidence against the pose and render pixels missing from the mask may be occlusion.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..sim.render import render_mask_coarse

__all__ = ["RenderCheck", "allowed_widths", "boundary_length_px", "render_misfit", "render_split"]


def _cauchy(r, c: float) -> np.ndarray:
    return 0.5 * c * c * np.log1p((r / c) ** 2).sum(-1)


def allowed_widths(
    residuals, q, lo, hi, *, step: float, tol: float, loss_scale: float = 3.0, window: int = 8
) -> np.ndarray:
    """Span (rad) of the values of each parameter that the mask cannot tell from the fit's.

    Parameters
    ----------
    residuals : callable
        ``residuals(Q (B, p)) -> (B, R)``, the tube fit's residual function (in sigmas).
    q : (p,) ndarray
        The fitted pose; the last entry is the roll (swept on the circle).
    lo, hi : (p,) ndarray
        Joint limits (the roll's are ignored).
    step : float
        Sweep spacing (rad).
    tol : float
        A value whose Cauchy cost exceeds the fit's by at most this is allowed.
    window : int
        Steps either side swept first; only a parameter whose allowed run reaches them is swept
        over its whole range (the result is that of the whole sweep).

    Returns
    -------
    (p,) ndarray
        ``W_j``, at least ``step`` (the sweep's resolution).
    """
    q = np.asarray(q, dtype=float)
    p = q.size
    grids, centre = [], []
    for j in range(p):
        if j == p - 1:
            v = q[j] + np.arange(-np.pi, np.pi, step)
            i0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (v - q[j]))))))
        else:
            v = np.arange(lo[j], hi[j] + 1e-12, step)
            i0 = int(np.argmin(np.abs(v - q[j])))
        grids.append(v)
        centre.append(i0)

    def costs(idx):
        # the Cauchy costs of the fit and of the given grid values of each parameter
        Q = [q[None]]
        for j, k in enumerate(idx):
            Qj = np.repeat(q[None], len(k), axis=0)
            Qj[:, j] = grids[j][k]
            Q.append(Qj)
        c = _cauchy(residuals(np.vstack(Q)), loss_scale)
        return c[0], np.split(c[1:], np.cumsum([len(k) for k in idx])[:-1])

    # a window of ``window`` steps either side first; a run that reaches its edge is swept over
    # the whole range (the same values, so the same widths as one full sweep)
    idx = []
    for j in range(p):
        m, i0 = len(grids[j]), centre[j]
        k = np.arange(i0 - window, i0 + window + 1)
        idx.append(k % m if j == p - 1 else k[(k >= 0) & (k < m)])
        if j == p - 1 and 2 * window + 1 >= m:
            idx[-1] = np.arange(m)
    c0, part = costs(idx)
    W = np.full(p, step)
    full = []
    for j in range(p):
        m, i0, k = len(grids[j]), centre[j], idx[j]
        ok = np.zeros(m, bool)
        ok[k] = part[j] <= c0 + tol
        wrap = j == p - 1
        edge = (ok[k[0]] and (wrap or k[0] > 0)) or (ok[k[-1]] and (wrap or k[-1] < m - 1))
        if len(k) < m and edge and ok[i0]:
            full.append(j)
            continue
        W[j] = _run_width(ok, i0, step, wrap=wrap)
    if full:
        _, part = costs([np.arange(len(grids[j])) if j in full else np.zeros(0, int) for j in range(p)])
        for j in full:
            W[j] = _run_width(part[j] <= c0 + tol, centre[j], step, wrap=j == p - 1)
    return W


def _run_width(ok, i0: int, step: float, *, wrap: bool) -> float:
    """Width of the run of allowed values around ``i0`` (far runs are left out: a pose swept out
    of the view leaves few residuals, and a strongly distorted lens folds it back in)."""
    if not ok[i0]:
        return step
    m = len(ok)
    if wrap and ok.all():
        return 2 * np.pi
    a = b = i0
    while (ok[(a - 1) % m] if wrap else a > 0 and ok[a - 1]) and (i0 - a) < m:
        a -= 1
    while (ok[(b + 1) % m] if wrap else b < m - 1 and ok[b + 1]) and (b - i0) < m:
        b += 1
    return min((b - a + 1) * step, 2 * np.pi if wrap else np.inf)


def boundary_length_px(mask) -> int:
    """Number of the mask's inner boundary pixels (8-connected), the outline's length in px."""
    m = np.asarray(mask, bool)
    inner = cv2.erode(m.view(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE).view(bool)
    return int(np.count_nonzero(m & ~inner))


def render_misfit(scene, q, mask, *, radius_px: float = 20.0) -> tuple[int, int]:
    """Pixels where the pose's render and the mask differ, and the mask's outline length (px).

    The rims are polygons of enough sides to stay within a quarter pixel of a circle of
    ``radius_px`` (the scene's projected radius, :mod:`poseflex_classic.flex.model.scales`).
    """
    n_rim = int(max(16, np.ceil(np.pi * np.sqrt(2.0 * radius_px))))
    ren = render_mask_coarse(scene, q, n_rim=n_rim, step_mm=0.5 * scene.arm.radius)
    m = np.asarray(mask, bool)
    return int(np.count_nonzero(ren != m)), boundary_length_px(m)


def render_split(scene, q, mask, *, radius_px: float = 20.0) -> tuple[int, int, int]:
    """The two directions of the render check: mask pixels outside the pose's render (evidence
    against the pose), render pixels missing from the mask (which an occluder may explain), and
    the mask's outline length (px); rims as in :func:`render_misfit`."""
    n_rim = int(max(16, np.ceil(np.pi * np.sqrt(2.0 * radius_px))))
    ren = render_mask_coarse(scene, q, n_rim=n_rim, step_mm=0.5 * scene.arm.radius)
    m = np.asarray(mask, bool)
    return int(np.count_nonzero(m & ~ren)), int(np.count_nonzero(ren & ~m)), boundary_length_px(m)


class RenderCheck:
    """:func:`render_split` of one scene, compiled (``_kernel.render_counts``): the pose is not
    drawn as an image, only the pixels of its rims' hulls inside their bounding box are visited.

    The same discs and rims as :func:`render_split` (``step_mm`` half the radius, rims of enough
    sides for ``radius_px``), each pixel set when its centre lies inside a piece's hull; the
    counts agree with :func:`render_split`'s to a few pixels per frame (OpenCV's fill of pieces
    narrower than two pixels differs; ``tests/flex/test_skeleton_honesty.py`` checks both).
    """

    def __init__(self, scene, *, radius_px: float = 20.0):
        from ._kernel import render_counts
        from .tube import kernel_geometry

        self._counts = render_counts
        arm = scene.arm
        step = 0.5 * arm.radius
        k = max(int(np.ceil(arm.length / step)) + 1, 2)
        s = np.linspace(0.0, arm.length, k)
        part = arm.part_of(s)
        lengths, *geometry = kernel_geometry(scene)
        self._args = (
            lengths,
            np.ascontiguousarray(part, dtype=np.int64),
            np.ascontiguousarray(s - arm.part_starts[part], dtype=float),
            *geometry,
            int(max(16, np.ceil(np.pi * np.sqrt(2.0 * radius_px)))),
        )
        self._mask = None

    def split(self, q, mask) -> tuple[int, int, int]:
        """``(excess, missing, outline length)`` of pose ``q`` against ``mask``, as
        :func:`render_split`; the mask's own terms are kept for the next call with it."""
        if self._mask is None or self._mask[0] is not mask:
            m = np.ascontiguousarray(np.asarray(mask, bool)).view(np.uint8)
            self._mask = (mask, m, int(np.count_nonzero(m)), boundary_length_px(mask))
        _, m, total, L = self._mask
        e, mi = self._counts(np.ascontiguousarray(q, dtype=float), *self._args, m, total)
        return int(e), int(mi), L
