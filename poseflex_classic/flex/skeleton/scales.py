"""The pixel scales of a scene, measured once: how wide and how long the arm looks in its camera.

Every pixel threshold of the skeleton estimator is a multiple of one of these (SPEC section 5:
"take every pixel scale from the scene"): the tube's projected radius, the arm's projected
length, the focal length and the image size. They come from projecting the backbone of a few
poses (straight, and each bend at half its limit toward four rolls) through the scene's camera:
the radius is the median of ``f r / z`` over the samples that land in the image, the length the
median over the poses of the projected backbone's length inside the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.arm import arm_frames

__all__ = ["SceneScales", "scene_scales"]


@dataclass(frozen=True)
class SceneScales:
    """The arm's size in the image of a scene.

    Attributes
    ----------
    radius_px : float
        Typical projected tube radius (px).
    length_px : float
        Typical projected length of the arm's backbone inside the image (px).
    focal_px : float
        Mean focal length (px).
    width, height : int
        Image size (px).
    """

    radius_px: float
    length_px: float
    focal_px: float
    width: int
    height: int

    @property
    def diagonal_px(self) -> float:
        """The image diagonal (px)."""
        return float(np.hypot(self.width, self.height))


def _poses(n: int, bend_limit: float) -> np.ndarray:
    q = [np.zeros(n + 2)]
    for roll in (0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi):
        x = np.zeros(n + 2)
        x[:n] = 0.5 * bend_limit
        x[-1] = roll
        q.append(x)
    return np.array(q)


def scene_scales(scene, *, n_samples: int = 120) -> SceneScales:
    """Measure a scene's pixel scales (module docstring).

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> s = scene_scales(default_scene())
    >>> bool(10 < s.radius_px < 60), bool(s.length_px > 100), s.width
    (True, True, 640)
    """
    cam, arm = scene.camera, scene.arm
    T = np.asarray(scene.T_cam_robot, dtype=float)
    H, W = cam.shape
    f = 0.5 * float(cam.fx + cam.fy)
    s = np.linspace(0.0, arm.length, n_samples)
    P = arm_frames(arm, _poses(arm.n_segments, arm.bend_limit), s)[0] @ T[:3, :3].T + T[:3, 3]  # (B, M, 3)
    z = P[..., 2]
    front = z > max(0.5 * arm.radius, 1e-3)
    uv = np.full((*P.shape[:-1], 2), np.nan)
    if front.any():
        from .tube import project

        uv[front] = project(cam, P[front])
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
    return SceneScales(radius_px, length_px, f, int(W), int(H))
