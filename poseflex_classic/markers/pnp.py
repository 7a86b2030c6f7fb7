"""Per-marker pose: IPPE for squares, both solutions kept, then Levenberg-Marquardt refinement.

``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` returns the two poses a planar square allows
(the flip ambiguity of a small, nearly fronto-parallel marker); each is refined with
``cv2.solvePnPRefineLM``. The ratio of their reprojection errors (worse / better) tells how sure
the choice is: near 1 the image cannot tell them apart and the estimators decide by kinematic
consistency.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from .robot import marker_corners

__all__ = ["MarkerPose", "rt_to_transform", "solve_marker_pose"]


def rt_to_transform(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=float).reshape(3)
    return T


@dataclass(frozen=True, eq=False)
class MarkerPose:
    """Both IPPE poses of one marker, best first.

    ``T_cam_marker`` is ``(2, 4, 4)``; ``errors`` their RMS reprojection errors (px);
    ``ratio = errors[1] / errors[0]`` (>= 1; large means unambiguous).
    """

    id: int
    T_cam_marker: np.ndarray
    errors: np.ndarray

    @property
    def ratio(self) -> float:
        return float(self.errors[1] / max(self.errors[0], 1e-12))

    @property
    def best(self) -> np.ndarray:
        return self.T_cam_marker[0]


def _rms(obj, img, rvec, tvec, camera: Camera) -> float:
    uv, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    return float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


def solve_marker_pose(corners_px, size: float, camera: Camera, marker_id: int = -1) -> MarkerPose:
    """Pose of a square marker from its four corners.

    Parameters
    ----------
    corners_px : (4, 2) array_like
        Detected corners, OpenCV order.
    size : float
        Marker side, mm.
    camera : Camera

    Returns
    -------
    MarkerPose
        Both solutions, refined with ``solvePnPRefineLM``, sorted by reprojection error.
    """
    img = np.asarray(corners_px, dtype=float).reshape(4, 1, 2)
    if not np.all(np.isfinite(img)):
        raise ValueError("corners_px must be finite")
    obj = marker_corners(size).reshape(4, 1, 3)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    if n < 1:
        raise ValueError(f"marker {marker_id}: IPPE found no pose")
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    Ts, errs = [], []
    for rv, tv in zip(rvecs[:2], tvecs[:2], strict=True):
        rv, tv = rv.copy(), tv.copy()
        rv, tv = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rv, tv, criteria=crit)
        Ts.append(rt_to_transform(rv, tv))
        errs.append(_rms(obj, img, rv, tv, camera))
    if len(Ts) == 1:
        Ts.append(Ts[0])
        errs.append(np.inf)
    order = np.argsort(errs)
    return MarkerPose(int(marker_id), np.array(Ts)[order], np.array(errs)[order])
