"""Which pose parameters a binary mask determines: the local observability test.

A parameter is *determined* by the mask of a pose when moving it by ``step_deg`` renders a mask
that differs from the pose's own by more than the renderer's own noise (XOR count): more than
``tol_px`` pixels and more than ``boundary_frac`` of the mask's boundary pixels. A move that
changes nothing (the roll of a straight arm) still flips 4-24 pixels along the boundary of the
simulator's mask, at most 2.9 % of its boundary pixels over twelve random scenes, while a 5-degree
move of a visible bend changes hundreds; so the defaults, 10 px and 5 %. Bends and yaw are
moved within the arm's joint limits (``bend_limit``, ``yaw_limit``; a move clipped to less than
half a step is not tried), the roll is moved on the circle. With ``require="both"`` every move
tried must change the mask (the mask pins the parameter on both sides); with ``"either"`` one
is enough (the negation is "the mask does not show it at all", as a hidden distal bend).

This is a local test, much cheaper than ``benchmarks/observability.py``'s scans of each whole
range, which also find distant poses with the same mask; it answers "could an estimator that
sees only this mask place this parameter within the step", the denominator of the benchmark's
"Acc5 where determined".
"""

from __future__ import annotations

import cv2
import numpy as np

from ..model.arm import wrap_angle
from ..sim.render import render_mask

__all__ = ["determined_parameters", "mask_xor"]


def mask_xor(a, b) -> int:
    """Number of pixels where two masks of the same shape differ."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"masks must have the same shape, got {a.shape} and {b.shape}")
    return int(np.count_nonzero(a != b))


def determined_parameters(
    scene,
    poses,
    *,
    step_deg: float = 5.0,
    tol_px: int = 10,
    boundary_frac: float = 0.05,
    params=None,
    require: str = "both",
    render=None,
) -> np.ndarray:
    """For each pose and parameter, whether the pose's mask determines it (module docstring).

    Parameters
    ----------
    scene : Scene
    poses : (N, n + 2) array_like
        Bends, yaw, roll (rad).
    step_deg : float
        The move tried each way (degrees).
    tol_px : int
        A move that changes at most this many pixels leaves the mask "the same".
    boundary_frac : float
        ... or at most this share of the mask's boundary pixels (8-connected inner boundary).
    params : sequence of int, optional
        Columns to test (negative indices allowed); the others come out False.
    require : {'both', 'either'}
        Every move tried must change the mask, or one is enough.
    render : callable, optional
        ``render(scene, pose) -> (H, W) bool``; :func:`~poseflex_classic.flex.sim.render.render_mask`
        (the simulator's mask) by default.

    Returns
    -------
    (N, n + 2) bool ndarray

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> determined_parameters(default_scene(), [[0.6, 0.4, 0.1, 0.5]]).tolist()
    [[True, True, True, True]]
    >>> determined_parameters(default_scene(), [[0.0, 0.0, 0.1, 0.5]], params=[-1]).tolist()  # straight: no roll
    [[False, False, False, False]]
    """
    if require not in ("both", "either"):
        raise ValueError(f"require must be 'both' or 'either', got {require!r}")
    if step_deg <= 0:
        raise ValueError(f"step_deg must be > 0, got {step_deg}")
    q = np.atleast_2d(np.asarray(poses, dtype=float))
    n_par = scene.arm.n_segments + 2
    if q.shape[1] != n_par:
        raise ValueError(f"poses must have {n_par} columns for this arm, got shape {q.shape}")
    render = render or render_mask
    cols = range(n_par) if params is None else sorted({int(j) % n_par for j in params})
    step = np.radians(step_deg)
    limits = [scene.arm.bend_limit] * scene.arm.n_segments + [scene.arm.yaw_limit]
    out = np.zeros(q.shape, bool)
    for i, t in enumerate(q):
        m0 = render(scene, t)
        inner = cv2.erode(m0.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        tol = max(float(tol_px), boundary_frac * np.count_nonzero(m0 & ~inner))
        for j in cols:
            changed = []
            for d in (-step, step):
                tt = t.copy()
                if j == n_par - 1:
                    tt[j] = wrap_angle(t[j] + d)
                else:
                    tt[j] = np.clip(t[j] + d, -limits[j], limits[j])
                    if abs(tt[j] - t[j]) < 0.5 * step:
                        continue
                changed.append(mask_xor(render(scene, tt), m0) > tol)
            out[i, j] = bool(changed) and (all(changed) if require == "both" else any(changed))
    return out
