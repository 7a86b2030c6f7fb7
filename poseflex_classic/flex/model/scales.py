"""The pixel scales of a scene, measured once: how wide and how long the arm looks in its camera.

A user's arm and endoscope differ from the built-in scene in radius, length, focal length and
image size, so every pixel threshold of the estimators is a multiple of one of these (SPEC
section 5: "take every pixel scale from the scene"). Only the noise scales of a mask itself
(quantisation to whole pixels) are pixels by nature and stay so.

They come from projecting the backbone of a few poses through the scene's camera: the straight
arm, and each bend at half its limit toward four rolls.

- ``radius_px``: the median of ``f r / z`` over the backbone samples of all those poses that land
  in the image, the arm's *typical* projected half-width;
- ``length_px``: the median over the poses of the projected backbone's length inside the image;
- ``straight_radius_px``: ``f r / z`` at the median depth of the *straight* arm's backbone points
  in front of the camera (the fit's reference: its thresholds were chosen on this one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...camera import project_points_fast
from .arm import arm_frames

__all__ = ["SceneScales", "scene_scales"]


@dataclass(frozen=True)
class SceneScales:
    """The arm's size in the image of a scene (:func:`scene_scales`).

    Attributes
    ----------
    radius_px : float
        Typical projected tube radius over the sampled poses (px).
    length_px : float
        Typical projected length of the arm's backbone inside the image (px).
    straight_radius_px : float
        Projected radius at the median depth of the straight arm's backbone (px).
    focal_px : float
        Mean focal length (px).
    width, height : int
        Image size (px).
    """

    radius_px: float
    length_px: float
    straight_radius_px: float
    focal_px: float
    width: int
    height: int

    @property
    def diagonal_px(self) -> float:
        """The image diagonal (px)."""
        return float(np.hypot(self.width, self.height))


def _poses(n: int, bend_limit: float) -> np.ndarray:
    q = [np.zeros(n + 2)]  # the straight arm first
    for roll in (0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi):
        x = np.zeros(n + 2)
        x[:n] = 0.5 * bend_limit
        x[-1] = roll
        q.append(x)
    return np.array(q)


def scene_scales(scene, *, n_samples: int = 120) -> SceneScales:
    """Measure a scene's pixel scales (module docstring).

    Raises ``ValueError`` when the straight arm is not in front of its camera.

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> s = scene_scales(default_scene())
    >>> bool(10 < s.radius_px < 60), bool(s.length_px > 100), bool(5 < s.straight_radius_px < 30), s.width
    (True, True, True, 640)
    """
    cam, arm = scene.camera, scene.arm
    T = np.asarray(scene.T_cam_robot, dtype=float)
    H, W = cam.shape
    f = 0.5 * float(cam.fx + cam.fy)
    s = np.linspace(0.0, arm.length, n_samples)
    P = arm_frames(arm, _poses(arm.n_segments, arm.bend_limit), s)[0] @ T[:3, :3].T + T[:3, 3]  # (B, M, 3)
    z = P[..., 2]

    z0 = z[0][z[0] > max(arm.radius, 1e-3)]  # the straight arm's points in front of the camera
    if z0.size == 0:
        raise ValueError("scene: the straight arm is not in front of its camera")
    straight_radius_px = f * arm.radius / float(np.median(z0))

    front = z > max(0.5 * arm.radius, 1e-3)
    uv = np.full((*P.shape[:-1], 2), np.nan)
    if front.any():
        Pf = P[front].copy()
        Pf[..., 2] = np.maximum(Pf[..., 2], 1e-3)
        uv[front] = project_points_fast(cam, Pf)
    inside = front & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    radius = f * arm.radius / np.maximum(z, arm.radius)
    radius_px = float(np.median(radius[inside])) if inside.any() else float(np.median(radius))
    lengths = []
    for b in range(len(P)):
        k = inside[b]
        seg = np.linalg.norm(np.diff(uv[b], axis=0), axis=1)
        lengths.append(float(np.nansum(np.where(k[1:] & k[:-1], seg, 0.0))))
    length_px = float(np.median(lengths))
    if length_px <= 0:
        length_px = f * arm.length / max(float(np.median(np.abs(z))), arm.radius)
    if not (math.isfinite(straight_radius_px) and straight_radius_px > 0):
        raise ValueError("scene: the straight arm is not in front of its camera")
    return SceneScales(radius_px, length_px, float(straight_radius_px), f, int(W), int(H))
