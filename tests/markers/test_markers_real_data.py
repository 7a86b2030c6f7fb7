"""OpenCV's ArUco tutorial photographs with OpenCV's golden corners (shared data README 8.2).

The images live in ``<repo>/../shared/data/opencv_aruco_charuco_tutorial`` (or
``$POSEFLEX_SHARED_DATA``); without them these tests skip.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from poseflex_classic.markers.detect import detect_markers, make_detector

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("POSEFLEX_SHARED_DATA", ROOT.parent / "shared" / "data"))
TUTORIAL = DATA / "opencv_aruco_charuco_tutorial"

pytestmark = pytest.mark.skipif(
    not (TUTORIAL / "singlemarkersoriginal.jpg").exists(),
    reason=f"OpenCV ArUco tutorial images not found in {TUTORIAL} (set POSEFLEX_SHARED_DATA)",
)

SINGLE = {
    40: [(359, 310), (404, 310), (410, 350), (362, 350)],
    98: [(427, 255), (469, 256), (477, 289), (434, 288)],
    62: [(233, 273), (190, 273), (196, 241), (237, 241)],
    23: [(298, 185), (334, 186), (335, 212), (297, 211)],
    124: [(425, 163), (430, 186), (394, 186), (390, 162)],
    203: [(195, 155), (230, 155), (227, 178), (190, 178)],
}


def _tutorial_dict():
    fs = cv2.FileStorage(str(TUTORIAL / "tutorial_dict.yml"), cv2.FILE_STORAGE_READ)
    d = cv2.aruco.Dictionary()
    assert d.readDictionary(fs.root())
    return d


def _check(det, golden, tol):
    found = det.as_dict()
    for i, corners in golden.items():
        assert i in found, f"id {i} not detected"
        np.testing.assert_allclose(found[i], np.array(corners, float), atol=tol)


def test_single_markers_golden_corners():
    img = cv2.imread(str(TUTORIAL / "singlemarkersoriginal.jpg"))
    det = detect_markers(img, make_detector("DICT_6X6_250", refine="none", small=False))
    assert set(det.ids.tolist()) == set(SINGLE)
    _check(det, SINGLE, 1.0)


def test_charuco_images_golden_markers():
    det = detect_markers(
        cv2.imread(str(TUTORIAL / "choriginal.jpg")),
        make_detector("DICT_6X6_250", refine="none", small=False),
    )
    assert sorted(det.ids.tolist()) == list(range(17))
    _check(
        det,
        {
            0: [(268, 77), (290, 80), (286, 97), (263, 94)],
            16: [(315, 368), (345, 373), (341, 403), (310, 398)],
        },
        1.0,
    )
    det = detect_markers(
        cv2.imread(str(TUTORIAL / "chocclusion_original.jpg")),
        make_detector("DICT_6X6_250", refine="none", small=False),
    )
    assert sorted(det.ids.tolist()) == [*range(11), 12, 15]
    _check(det, {15: [(202, 314), (230, 322), (220, 349), (191, 341)]}, 1.0)


def test_grid_board_with_custom_dictionary():
    det = detect_markers(
        cv2.imread(str(TUTORIAL / "gboriginal.jpg")),
        make_detector(_tutorial_dict(), refine="none", small=False),
    )
    assert sorted(det.ids.tolist()) == list(range(35))
    _check(
        det,
        {
            0: [(252, 74), (286, 81), (274, 102), (238, 95)],
            34: [(349, 325), (399, 336), (386, 378), (335, 366)],
        },
        1.0,
    )


def test_diamonds_from_our_detections():
    d = _tutorial_dict()
    fs = cv2.FileStorage(str(TUTORIAL / "detector_params.yml"), cv2.FILE_STORAGE_READ)
    params = cv2.aruco.DetectorParameters()
    assert params.readDetectorParameters(fs.root())
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    params.validBitIdThreshold = 0.5
    img = cv2.imread(str(TUTORIAL / "diamondmarkers.jpg"))
    det = detect_markers(img, make_detector(d, params=params))
    assert sorted(det.ids.tolist()) == sorted([4, 12, 11, 3, 12, 10, 12, 10, 10, 11, 2, 11])
    board = cv2.aruco.CharucoBoard((3, 3), 0.4, 0.25, d)
    charuco = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    corners = tuple(c.reshape(1, 4, 2).astype(np.float32) for c in det.corners)
    dc, dids, _, _ = charuco.detectDiamonds(
        img, markerCorners=corners, markerIds=np.ascontiguousarray(det.ids.reshape(-1, 1), np.int32)
    )
    got = {
        tuple(i): c
        for i, c in zip(
            np.asarray(dids).reshape(-1, 4).tolist(), np.asarray(dc).reshape(-1, 4, 2), strict=True
        )
    }
    gold = {
        (10, 4, 11, 12): [(195.1, 150.4), (213.0, 200.7), (135.9, 214.8), (121.9, 163.0)],
        (10, 3, 11, 12): [(500.6, 170.8), (501.4, 208.0), (445.7, 199.3), (447.3, 162.8)],
        (10, 2, 11, 12): [(342.9, 360.7), (359.2, 328.2), (400.3, 344.1), (385.2, 377.9)],
    }
    assert set(got) == set(gold)
    for key, corners_ in gold.items():
        np.testing.assert_allclose(got[key], np.array(corners_), atol=0.5)
