"""The pixel scales of a scene, from which the fit takes every pixel threshold.

A user's arm and endoscope differ from the built-in scene in radius, length, focal length and
image size, so no threshold of the fit is a pixel count of its own: each is a multiple of the
arm's projected radius (:attr:`PixelScales.radius_px`, the tube's half-width at the median depth
of the straight arm's backbone) or of the mask's outline length. The noise scales of the mask
itself (quantisation to whole pixels: ``huber_px``, ``sdf_smooth_px``) are pixels by nature and
stay so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...camera import project_points, transform_points
from ..model.arm import backbone

__all__ = ["PixelScales", "scene_pixel_scales"]


@dataclass(frozen=True)
class PixelScales:
    """The scene's pixel scales (:func:`scene_pixel_scales`).

    Attributes
    ----------
    radius_px : float
        The tube's projected radius at the median depth of the straight arm's backbone points in
        front of the camera (px).
    length_px : float
        Projected length of the straight arm's backbone inside the image (px).
    focal_px : float
        Mean of ``fx`` and ``fy`` (px).
    diag_px : float
        The image's diagonal (px).
    """

    radius_px: float
    length_px: float
    focal_px: float
    diag_px: float


def scene_pixel_scales(scene) -> PixelScales:
    """The pixel scales of ``scene`` (its straight arm as its camera sees it).

    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> s = scene_pixel_scales(default_scene())
    >>> 5 < s.radius_px < 30 and s.length_px > 100
    True
    """
    cam, arm = scene.camera, scene.arm
    pts, _ = backbone(arm, np.zeros(arm.n_segments + 2), n_points=200)
    z = transform_points(scene.T_cam_robot, pts)[:, 2]
    focal = 0.5 * (cam.fx + cam.fy)
    front = z > max(arm.radius, 1e-3)
    depth = float(np.median(z[front])) if front.any() else float("nan")
    radius_px = focal * arm.radius / depth if math.isfinite(depth) else float("nan")
    uv = project_points(cam, pts[front], scene.T_cam_robot) if front.any() else np.zeros((0, 2))
    W, H = cam.size
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    steps = np.linalg.norm(np.diff(uv, axis=0), axis=1) if len(uv) > 1 else np.zeros(0)
    length_px = float(np.sum(steps[inside[1:] & inside[:-1]]))
    if not (math.isfinite(radius_px) and radius_px > 0):
        raise ValueError("scene: the straight arm is not in front of its camera")
    return PixelScales(float(radius_px), length_px, float(focal), float(math.hypot(W, H)))
