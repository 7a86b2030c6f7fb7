"""ArUco detection with ``cv2.aruco.ArucoDetector``, set up for small markers.

:func:`detect_markers` returns every decoded marker; :func:`select_markers` keeps the ids a robot
knows (unknown ids are ignored) and separates the ids seen more than once, which the estimators
resolve by kinematic consistency or report.

Corner refinement for small markers (10 mm at 70 cm is about 14 px, 2.4 px per bit cell): the
default window of ``CORNER_REFINE_SUBPIX`` (5 px) reaches across a whole cell and drags corners
toward the inner bits, so we use a 2 px window; ``bench`` measures the choices
(``none``, ``subpix``, ``contour``, ``apriltag``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Detections", "detect_markers", "make_detector", "select_markers"]

_REFINE = {
    "none": "CORNER_REFINE_NONE",
    "subpix": "CORNER_REFINE_SUBPIX",
    "contour": "CORNER_REFINE_CONTOUR",
    "apriltag": "CORNER_REFINE_APRILTAG",
}


@dataclass(frozen=True, eq=False)
class Detections:
    """Decoded markers of one image.

    ``ids`` is ``(k,)`` int, ``corners`` ``(k, 4, 2)`` float pixels in OpenCV's order (TL, TR, BR,
    BL); ``duplicates`` maps an id seen more than once to all its ``(4, 2)`` corner sets.
    """

    ids: np.ndarray
    corners: np.ndarray
    duplicates: dict

    def __len__(self) -> int:
        return int(self.ids.size)

    def as_dict(self) -> dict[int, np.ndarray]:
        return {int(i): c for i, c in zip(self.ids, self.corners, strict=True)}


def _dictionary(dictionary):
    if isinstance(dictionary, str):
        if not hasattr(cv2.aruco, dictionary):
            raise ValueError(f"dictionary: unknown ArUco dictionary {dictionary!r}")
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return dictionary


def make_detector(
    dictionary="DICT_4X4_50", *, refine: str = "subpix", small: bool = True, params=None
):
    """A ``cv2.aruco.ArucoDetector``.

    Parameters
    ----------
    dictionary : str or cv2.aruco.Dictionary
    refine : {'none', 'subpix', 'contour', 'apriltag'}
        Corner refinement.
    small : bool
        Settings for markers of 10-30 px: smaller minimum perimeter, a finer bit sampling and a
        2 px refinement window. False keeps OpenCV's defaults (apart from ``refine``).
    params : cv2.aruco.DetectorParameters, optional
        Used as given (``refine`` and ``small`` are then ignored).
    """
    if refine not in _REFINE:
        raise ValueError(f"refine must be one of {sorted(_REFINE)}, got {refine!r}")
    if params is None:
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = getattr(cv2.aruco, _REFINE[refine])
        if small:
            params.minMarkerPerimeterRate = 0.01
            params.perspectiveRemovePixelPerCell = 8
            params.cornerRefinementWinSize = 2
            params.cornerRefinementMinAccuracy = 0.01
            params.cornerRefinementMaxIterations = 50
            params.minCornerDistanceRate = 0.05
            params.minMarkerDistanceRate = 0.02
    return cv2.aruco.ArucoDetector(_dictionary(dictionary), params)


def _gray(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        return cv2.cvtColor(
            image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        )
    if image.ndim != 2:
        raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {image.shape}")
    return image


def detect_markers(
    image, detector=None, *, dictionary="DICT_4X4_50", refine: str = "subpix"
) -> Detections:
    """Detect and decode ArUco markers.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 ndarray
    detector : cv2.aruco.ArucoDetector, optional
        Built with :func:`make_detector` from ``dictionary`` and ``refine`` when None.

    Returns
    -------
    Detections
        All decoded markers, sorted by id (``duplicates`` empty; see :func:`select_markers`).
    """
    if detector is None:
        detector = make_detector(dictionary, refine=refine)
    corners, ids, _ = detector.detectMarkers(_gray(image))
    if ids is None or len(corners) == 0:
        return Detections(np.zeros(0, int), np.zeros((0, 4, 2)), {})
    ids = np.asarray(ids, dtype=int).ravel()
    C = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    order = np.argsort(ids, kind="stable")
    return Detections(ids[order], C[order], {})


def _perimeter(c: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))


def select_markers(det: Detections, known_ids) -> Detections:
    """Keep the known ids; resolve or set apart ids seen more than once.

    Copies of one id that overlap (centres closer than half a side: the detector found the same
    marker twice, e.g. on the inner and outer contour of its border) are merged, keeping the
    largest. Copies in different places stay in ``duplicates``, for the estimator to resolve.
    """
    known = {int(i) for i in known_ids}
    keep, dup = [], {}
    ids = det.ids.tolist()
    for i in sorted(set(ids) & known):
        idx = [k for k, j in enumerate(ids) if j == i]
        groups: list[list[int]] = []
        for k in sorted(idx, key=lambda k: -_perimeter(det.corners[k])):
            c = det.corners[k].mean(axis=0)
            for g in groups:
                g0 = det.corners[g[0]]
                if np.linalg.norm(g0.mean(axis=0) - c) < _perimeter(g0) / 8:
                    g.append(k)
                    break
            else:
                groups.append([k])
        if len(groups) == 1:
            keep.append(groups[0][0])
        else:
            dup[i] = np.array([det.corners[g[0]] for g in groups])
    keep.sort()
    return Detections(det.ids[keep], det.corners[keep].reshape(-1, 4, 2), dup)
