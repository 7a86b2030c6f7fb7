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

__all__ = [
    "Detections",
    "detect_markers",
    "make_detector",
    "refine_corners_edges",
    "select_markers",
]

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
        Settings for markers of 10-40 px: smaller minimum perimeter, two adaptive-threshold
        windows, a finer bit sampling and a 2 px refinement window. False keeps OpenCV's defaults
        (apart from ``refine``).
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
            # two threshold windows (5 and 15 px) instead of OpenCV's three (3, 13, 23): as many
            # 10-40 px markers found on our renders, in half the time (bench)
            params.adaptiveThreshWinSizeMin = 5
            params.adaptiveThreshWinSizeMax = 15
            params.adaptiveThreshWinSizeStep = 10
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


def refine_corners_edges(
    image, corners, camera, *, cells: int = 6, n_points: int = 7
) -> np.ndarray:
    """Sub-pixel corners from the four outer edges of each marker's black border.

    OpenCV's corners of small markers sit 0.2-0.6 px inside the true square (measured on our
    renders, whose edges are exact). Here each side is sampled along its normal at ``n_points``
    places; the edge is where the profile crosses halfway between the black border and the white
    quiet zone (unbiased for a symmetric blur); the edge points are undistorted, a line is fitted to
    each side, and adjacent lines are intersected and distorted back. A corner that would move by
    more than half a bit cell keeps its input value.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 ndarray
    corners : (k, 4, 2) array_like
        Corners from the detector, OpenCV order.
    camera : Camera
    cells : int
        Bits across the marker including its border (6 for 4x4 dictionaries).

    Returns
    -------
    corners : (k, 4, 2) ndarray
    """
    C = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    if C.shape[0] == 0:
        return C.copy()
    gray = _gray(image).astype(np.float32)
    k = C.shape[0]
    A, B = C, np.roll(C, -1, axis=1)  # side j runs from corner j to corner j+1
    centre = C.mean(axis=1, keepdims=True)
    side = np.linalg.norm(B - A, axis=2)  # (k, 4)
    cell = side.mean(axis=1)[:, None] / cells  # (k, 1)
    tang = (B - A) / side[..., None]
    normal = np.stack([tang[..., 1], -tang[..., 0]], axis=-1)
    mid = (A + B) / 2
    flip = np.sum((mid - centre) * normal, axis=-1) < 0
    normal[flip] *= -1  # outward
    t = np.linspace(0.2, 0.8, n_points)
    s = np.linspace(-0.75, 0.9, 23)  # in cells, outward positive
    P = A[:, :, None, :] + (B - A)[:, :, None, :] * t[None, None, :, None]  # (k, 4, m, 2)
    off = s[None, None, None, :, None] * cell[:, :, None, None, None] * normal[:, :, None, None, :]
    S = P[:, :, :, None, :] + off  # (k, 4, m, ns, 2)
    mx = S[..., 0].astype(np.float32).reshape(-1, s.size)
    my = S[..., 1].astype(np.float32).reshape(-1, s.size)
    prof = cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(k, 4, n_points, s.size).astype(float)
    inner, outer = (s < -0.35) & (s > -0.7), s > 0.4
    dark = prof[..., inner].mean(axis=-1)
    bright = prof[..., outer].mean(axis=-1)
    half = (dark + bright) / 2
    above = prof >= half[..., None]
    # first crossing from dark to bright, scanning outward from the innermost sample
    idx = np.argmax(above, axis=-1)  # first sample at or above half
    idx = np.clip(idx, 1, s.size - 1)
    i0 = idx - 1
    p0 = np.take_along_axis(prof, i0[..., None], -1)[..., 0]
    p1 = np.take_along_axis(prof, idx[..., None], -1)[..., 0]
    frac = np.clip((half - p0) / np.where(p1 - p0 == 0, 1e-9, p1 - p0), 0.0, 1.0)
    s_edge = s[i0] + frac * (s[1] - s[0])  # cells
    valid = (
        (bright - dark > 20.0) & np.all(above[..., -3:], axis=-1) & ~np.any(above[..., :3], axis=-1)
    )
    E = P + (s_edge * cell[:, :, None])[..., None] * normal[:, :, None, :]  # (k, 4, m, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    En = cv2.undistortPoints(E.reshape(-1, 1, 2), camera.K, camera.dist, criteria=crit).reshape(
        E.shape
    )
    # a total-least-squares line per side (weighted by the valid edge points), in one batch
    w = valid.astype(float)
    cnt = w.sum(axis=-1)  # (k, 4)
    c0 = np.einsum("ksm,ksmd->ksd", w, En) / np.maximum(cnt, 1)[..., None]
    D = En - c0[:, :, None, :]
    cov = np.einsum("ksm,ksmi,ksmj->ksij", w, D, D)
    _, vecs = np.linalg.eigh(cov)
    nrm = vecs[..., :, 0]  # eigenvector of the smallest eigenvalue: the line normal
    lines = np.concatenate([nrm, -np.sum(nrm * c0, axis=-1, keepdims=True)], axis=-1)
    h = np.cross(np.roll(lines, 1, axis=1), lines)  # corner j: side j-1 meets side j
    good = np.all(cnt >= 3, axis=1) & np.all(np.abs(h[..., 2]) > 1e-12, axis=1)
    out = C.copy()
    if not np.any(good):
        return out
    xy = h[good, :, :2] / h[good, :, 2:]
    pts3 = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=-1).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), camera.K, camera.dist)
    uv = uv.reshape(-1, 4, 2)
    moved = np.linalg.norm(uv - C[good], axis=-1).max(axis=1)
    accept = np.all(np.isfinite(uv), axis=(1, 2)) & (moved < 0.75 * cell[good, 0])
    idx = np.nonzero(good)[0][accept]
    out[idx] = uv[accept]
    return out
