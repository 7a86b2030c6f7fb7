"""The global search for the tube fit's starts: a beam search along the arm's chain in the image.

The arm is a chain from a fixed root, so the image of its first segment depends on the first
bend, the yaw and the roll only, that of the second on those and the second bend, and so on.
The search scores the chain one segment at a time against the mask: a table of every
(first bend, yaw, roll) over the joint limits (SPEC section 5) at spacing ``step``, its
backbone samples projected once per scene, is scored against the observed skeleton curve and
mask; the ``beam`` best are extended by every value of the next bend, scored on that segment's
samples, and so on to the tip. A sample's misfit (:func:`._kernel.chain_costs`) is its distance
to the observed skeleton curve plus the difference between its depth inside the mask and the
tube's projected half-width there (the width tells near from far), each capped at the scene's
projected radius; the complete chains also pay for observed curve points they leave uncovered
and for a visible tip they miss. The ``n_best`` best chains, at least a cell apart, start the
tube fit.

Compared with scoring the tube fit's residuals on a full grid (:func:`.tube.grid_starts`) the
chain search visits a few tens of thousands of partial poses instead of up to 10^5 full ones,
and its score measures where the arm lies in the image rather than the outline's residuals, which
a coarse grid cell half a step from the truth does not meet.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..model.arm import ArmConfig
from ._kernel import chain_costs, chain_samples, cover_costs
from .tube import kernel_geometry

__all__ = ["ChainSearch"]


def _best(c, k: int) -> np.ndarray:
    """Indices of the ``k`` smallest of ``c``, in order (ties by index)."""
    if len(c) > k:
        idx = np.argpartition(c, k - 1)[:k]
        return idx[np.lexsort((idx, c[idx]))]
    return np.argsort(c, kind="stable")


def _centres(a: float, b: float, step: float) -> np.ndarray:
    k = max(1, int(np.ceil((b - a) / step - 1e-9)))
    return a + (b - a) * (np.arange(k) + 0.5) / k


class ChainSearch:
    """The chain search of one scene (module docstring).

    Parameters
    ----------
    scene : Scene
    radius_px : float
        The scene's projected tube radius (the misfits' cap).
    step : float
        Spacing (rad) of the first bend, the yaw and the roll.
    beam : int
        Partial chains kept after each segment.
    n_per_segment : int
        Backbone samples per segment (the proximal and tip parts get two).
    out_cost, pre_cost : float
        Cost, in radii, of a sample outside the image after and before the chain entered it.
    bend_step : float, optional
        Spacing (rad) of the bends after the first (default ``step``).
    """

    def __init__(
        self, scene, radius_px: float, *, step: float = 0.1, beam: int = 200, n_per_segment: int = 6,
        out_cost: float = 2.0, pre_cost: float = 2.0, bend_step: float | None = None,
    ):  # fmt: skip
        arm: ArmConfig = scene.arm
        cam = scene.camera
        self.n = n = arm.n_segments
        self.step, self.beam = float(step), int(beam)
        self.cap = float(radius_px)
        self.out_cost = float(out_cost)
        self.pre_cost = float(pre_cost)
        self.bend_limit, self.yaw_limit = float(arm.bend_limit), float(arm.yaw_limit)
        self._args_geo = kernel_geometry(scene)
        self.H, self.W = cam.shape
        lengths = arm.part_lengths

        def samples(p: int, k: int):
            if lengths[p] <= 0:
                return np.zeros(0, np.int64), np.zeros(0)
            u = lengths[p] * np.arange(1, k + 1) / k
            return np.full(k, p, np.int64), u

        # stage j scores part j + 1 (segment j + 1); stage 0 also the proximal part, the last
        # stage also the tip part
        self._stages = []
        for j in range(n):
            parts = ([0] if j == 0 else []) + [j + 1] + ([n + 1] if j == n - 1 else [])
            ps, us = zip(*(samples(p, 2 if p in (0, n + 1) else n_per_segment) for p in parts), strict=True)
            self._stages.append((np.concatenate(ps), np.concatenate(us)))
        # the first stage's table, projected once
        b1 = _centres(0.0, self.bend_limit, step)
        yw = _centres(-self.yaw_limit, self.yaw_limit, step) if self.yaw_limit > 0 else np.zeros(1)
        rl = np.linspace(-np.pi, np.pi, max(4, int(np.ceil(2 * np.pi / step))), endpoint=False)
        A, G, D = np.meshgrid(b1, yw, rl, indexing="ij")
        Q = np.zeros((A.size, n + 2))
        Q[:, 0], Q[:, n], Q[:, n + 1] = A.ravel(), G.ravel(), D.ravel()
        # a fixed shuffle: among equal costs (chains all out of view) the beam keeps a spread
        self._Q1 = Q[np.random.default_rng(0).permutation(len(Q))]
        self._S1 = self._samples(self._Q1, 0)
        self._bends = _centres(-self.bend_limit, self.bend_limit, step if bend_step is None else bend_step)

    def _samples(self, Q, stage: int) -> np.ndarray:
        lengths, R, t, K, k, r, rmax = self._args_geo
        part, us = self._stages[stage]
        return chain_samples(np.ascontiguousarray(Q), lengths, part, us, R, t, K, k, r, rmax)

    def _context(self, field, origin, curve_px, tip_px, tip_in_view, extra_px=None, on_curve=True):
        """The per-frame inputs of the scores: the skeleton curve's distance image and the rest."""
        cap = self.cap
        ou, ov = float(origin[0]), float(origin[1])
        h, w = field.shape
        img = np.full((h, w), 255, np.uint8)
        pts = np.round((np.asarray(curve_px, float) - [ou, ov]) * 16).astype(np.int32)
        cv2.polylines(img, [pts[:, None, :]], False, 0, 1, cv2.LINE_8, 4)
        if extra_px is not None and len(extra_px):
            # skeleton pixels of pieces cut off by an occluder count as the curve's
            e = np.round(np.asarray(extra_px, float) - [ou, ov]).astype(int)
            ok = (e[:, 0] >= 0) & (e[:, 0] < w) & (e[:, 1] >= 0) & (e[:, 1] < h)
            img[e[ok, 1], e[ok, 0]] = 0
        dskel = cv2.distanceTransform(img, cv2.DIST_L2, 3).astype(np.float64)
        if not on_curve:
            dskel[:] = 0.0  # the curve is no skeleton: its points only need covering
        obs = np.asarray(curve_px, float)
        obs = obs[np.unique(np.linspace(0, len(obs) - 1, 10).round().astype(int))]
        return dict(
            args=(dskel, np.ascontiguousarray(field, dtype=float), ou, ov, float(self.W), float(self.H), cap,
                  self.out_cost * cap if tip_in_view else 0.0, self.pre_cost * cap),
            obs=np.ascontiguousarray(obs),
            tip=None if tip_px is None else np.asarray(tip_px, float),
        )  # fmt: skip

    def _finish(self, ctx, S, c):
        """Costs of complete chains: plus the observed curve points left uncovered and the
        distance of the chain's end from a visible tip."""
        cap = self.cap
        c = c + cover_costs(S, ctx["obs"], cap)
        if ctx["tip"] is not None:
            d = np.hypot(*(S[:, -1, :2] - ctx["tip"]).T)
            c = c + np.minimum(np.nan_to_num(d, nan=np.inf), 3.0 * cap)
        return c

    def score(self, Q, field, origin, curve_px, tip_px=None, *, tip_in_view: bool = True) -> np.ndarray:
        """The search's cost of complete poses ``Q`` ``(B, n + 2)`` (lower is better)."""
        ctx = self._context(field, origin, curve_px, tip_px, tip_in_view)
        Q = np.ascontiguousarray(np.atleast_2d(np.asarray(Q, dtype=float)))
        S = np.concatenate([self._samples(Q, j) for j in range(self.n)], axis=1)
        return self._finish(ctx, S, chain_costs(S, *ctx["args"], np.zeros(len(Q), np.bool_)))

    def search(
        self, field, origin, curve_px, tip_px=None, *, tip_in_view: bool = True, n_best: int = 4, extra_px=None,
        on_curve: bool = True,
    ) -> np.ndarray:  # fmt: skip
        """The ``n_best`` chains (``(k, n + 2)`` poses, k <= n_best) that best fit the mask.

        Parameters
        ----------
        field : (h, w) ndarray
            The mask's signed distance (outside > 0) on a crop whose top-left pixel is ``origin``.
        curve_px : (K, 2) ndarray
            The observed skeleton curve, root to tip (image pixels).
        tip_px : (2,) array_like, optional
            The mask's far end, matched by the chain's end where given.
        tip_in_view : bool
            False when the mask's tip is cut by the image border: samples outside the image then
            cost nothing (the arm goes on out of view), otherwise ``2 cap`` each.
        extra_px : (P, 2) ndarray, optional
            Further skeleton pixels (of pieces of the arm an occluder cut off the curve's).
        on_curve : bool
            False when ``curve_px`` is no skeleton (a stub of the arm): samples then pay for
            their depth in the mask only, and the curve's points for being left uncovered.
        """
        ctx = self._context(field, origin, curve_px, tip_px, tip_in_view, extra_px, on_curve)

        def cost(S, entered):
            return chain_costs(S, *ctx["args"], entered)

        e = np.zeros(len(self._Q1), np.bool_)
        c = cost(self._S1, e)
        keep = _best(c, self.beam)
        Q, S, c, e = self._Q1[keep], self._S1[keep], c[keep], e[keep]
        nb = len(self._bends)
        for j in range(1, self.n):
            Qn = np.repeat(Q, nb, axis=0)
            Qn[:, j] = np.tile(self._bends, len(Q))
            Sn = self._samples(Qn, j)
            en = np.repeat(e, nb)
            cn = np.repeat(c, nb) + cost(Sn, en)
            Sn = np.concatenate([np.repeat(S, nb, axis=0), Sn], axis=1)
            if j < self.n - 1:
                keep = _best(cn, self.beam)
                Q, S, c, e = Qn[keep], Sn[keep], cn[keep], en[keep]
            else:
                Q, S, c = Qn, Sn, cn
        c = self._finish(ctx, S, c)
        order = np.argsort(c, kind="stable")[: 50 * n_best]
        # greedily the cheapest chains at least a cell apart (roll on the circle)
        picked: list[int] = []
        free = np.ones(len(order), bool)
        while len(picked) < n_best and free.any():
            i = order[int(np.argmax(free))]
            picked.append(int(i))
            dq = np.abs(Q[order] - Q[i])
            dq[:, -1] = np.abs(np.angle(np.exp(1j * dq[:, -1])))
            free &= ~np.all(dq <= 1.5 * self.step, axis=1)
        return Q[picked]
