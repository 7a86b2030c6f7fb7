"""Where the arm enters the image and how thick it is there, from the scene alone.

The root of the arm is fixed in the camera frame (``T_cam_robot``); only the pose moves the rest.
The straight arm (every bend, yaw and roll zero) leaves the root along the root tangent; the
first of its backbone points that projects inside the image is the *entry*, and the arm's
projected radius there, ``f r / z``, its thickness. A yawed or bent arm enters near the same
place when the root lies outside the view (the usual endoscope, SPEC section 5's default scene),
and at the root itself when the root is in view. The far end of the straight arm gives the
smallest radius the segmenter should expect, which sets its smallest feature size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...camera import project_points_fast

__all__ = ["ArmEntry", "arm_entry"]


@dataclass(frozen=True)
class ArmEntry:
    """The arm's entry into the image.

    Attributes
    ----------
    uv_px : (2,) ndarray
        Pixel where the straight arm first appears in the image (clipped to it).
    radius_px : float
        The arm's projected radius there (px).
    far_radius_px : float
        Its projected radius at the far end of the straight arm (px): the thinnest part to expect.
    """

    uv_px: np.ndarray
    radius_px: float
    far_radius_px: float


def arm_entry(scene, *, n: int = 200) -> ArmEntry:
    """The entry point and radii of the straight arm in ``scene``'s image.

    Parameters
    ----------
    scene : Scene
    n : int
        Backbone samples.

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> e = arm_entry(default_scene())
    >>> [round(float(x), -1) for x in e.uv_px], 90 < e.radius_px < 140, e.far_radius_px < 30
    ([320.0, 480.0], True, True)
    """
    cam = scene.camera
    H, W = cam.shape
    T = scene.T_cam_robot
    root, tangent = T[:3, 3], T[:3, 0]
    s = np.linspace(0.0, scene.arm.length, n)
    p = root[None, :] + s[:, None] * tangent[None, :]
    r = float(scene.arm.radius)
    f = float(max(cam.fx, cam.fy))
    ahead = p[:, 2] > r
    uv = np.full((n, 2), np.nan)
    if ahead.any():
        rn = np.hypot(p[ahead, 0], p[ahead, 1]) / p[ahead, 2]
        ok = rn < 0.98 * cam.max_valid_radius()
        idx = np.nonzero(ahead)[0][ok]
        uv[idx] = project_points_fast(cam, p[idx])
    inside = np.isfinite(uv[:, 0]) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5)
    inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
    if inside.any():
        k = int(np.argmax(inside))
        k_far = int(np.nonzero(inside)[0][-1])
    else:  # the straight arm is out of view: the border point towards the root
        k = k_far = n - 1
        d = root[:2] / max(root[2], r) if root[2] > 0 else root[:2]
        d = d / max(np.hypot(*d), 1e-9)
        uv[k] = [cam.cx + d[0] * W, cam.cy + d[1] * H]
    uv_k = np.clip(uv[k], [0.0, 0.0], [W - 1.0, H - 1.0])
    radius = f * r / max(p[k, 2], r)
    far = f * r / max(p[k_far, 2], r)
    return ArmEntry(uv_px=uv_k, radius_px=float(radius), far_radius_px=float(min(far, radius)))
