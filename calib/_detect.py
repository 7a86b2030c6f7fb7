"""Finding a calibration board in images, folders and videos.

Chessboards: OpenCV's sector-based detector (``findChessboardCornersSB``, Duda & Frese 2018)
and the classic quad detector (``findChessboardCorners``) followed by ``cornerSubPix``; each
detection records which one found it. ChArUco boards: ``cv2.aruco.CharucoDetector`` and
``CharucoBoard.matchImagePoints``. A frame where nothing is found keeps its row with a reason, so
no image is dropped silently.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poseflex_classic.errors import InputError

from ._board import Board

__all__ = [
    "DETECTORS",
    "Detection",
    "detect_board",
    "detect_sources",
    "iter_frames",
    "summarize_detections",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
DETECTORS = ("auto", "sb", "classic")


@dataclass(frozen=True, eq=False)
class Detection:
    """The board corners found in one image.

    Attributes
    ----------
    source : str
        The image path, or ``'video.mp4#frame=12'``.
    ok : bool
        Whether enough corners were found to use the view.
    image_size : (width, height) or None
        None when the image could not be read.
    uv_px : (N, 2) ndarray
        Corner pixels.
    ids : (N,) ndarray of int
        Row of each corner in ``Board.object_points()``.
    detector : str
        ``'sb'``, ``'classic+subpix'``, ``'charuco'`` or ``''`` when nothing was found.
    reason : str
        Why the view is unusable (``'unreadable'``, ``'no board found'``, ...); empty when ok.
    """

    source: str
    ok: bool
    image_size: tuple[int, int] | None
    uv_px: np.ndarray
    ids: np.ndarray
    detector: str = ""
    reason: str = ""

    @property
    def n(self) -> int:
        return int(self.ids.size)

    def object_points(self, board: Board) -> np.ndarray:
        """The board points ``(N, 3)`` mm matching ``uv_px``."""
        return board.object_points()[self.ids]


def _failed(source: str, size, reason: str) -> Detection:
    return Detection(source, False, size, np.zeros((0, 2)), np.zeros(0, dtype=int), "", reason)


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img.astype(float), 0, 255).astype(np.uint8)
    return img


def detect_board(
    image: np.ndarray,
    board: Board,
    *,
    detector: str = "auto",
    subpix_window: int = 5,
    source: str = "",
    min_corners: int = 6,
) -> Detection:
    """Find the board's corners in one image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) ndarray
        8-bit gray or BGR image.
    board : Board
    detector : {'auto', 'sb', 'classic'}
        Chessboard only: the sector-based detector, the classic one with sub-pixel refinement,
        or the classic one first and the sector-based one where it fails (``'auto'``; on
        OpenCV's left01..14 the classic corners fit better, RMS 0.196 against 0.256 px).
    subpix_window : int
        ``winSize`` of ``cornerSubPix`` after the classic detector, the half side of the
        search window: 5 (an 11x11 window, OpenCV's Python calibration test) or 11 (OpenCV's
        calibration sample). Larger windows blur corners of small or tilted boards.
    source : str
        A label for the detection (the file name).
    min_corners : int
        ChArUco only: fewer interpolated corners than this make the view unusable.

    Returns
    -------
    Detection
    """
    import cv2

    if detector not in DETECTORS:
        raise InputError(f"detector must be one of {', '.join(DETECTORS)}, got {detector!r}")
    if int(subpix_window) < 1:
        raise InputError(f"subpix_window must be >= 1, got {subpix_window}")
    gray = _gray(image)
    size = (int(gray.shape[1]), int(gray.shape[0]))
    if board.kind == "charuco":
        cb = board.cv_board()
        det = cv2.aruco.CharucoDetector(cb)
        corners, ids, _, marker_ids = det.detectBoard(gray)
        if ids is None or len(ids) == 0:
            n_markers = 0 if marker_ids is None else len(marker_ids)
            return _failed(source, size, f"no charuco corners found ({n_markers} markers)")
        ids = np.asarray(ids, dtype=int).ravel()
        uv = np.asarray(corners, dtype=float).reshape(-1, 2)
        if ids.size < max(int(min_corners), 4):
            return Detection(source, False, size, uv, ids, "charuco", f"only {ids.size} corners")
        if cb.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return Detection(source, False, size, uv, ids, "charuco", "corners are collinear")
        return Detection(source, True, size, uv, ids, "charuco")

    pattern = board.pattern_size
    all_ids = np.arange(board.n_corners)
    order = {"auto": ("classic", "sb"), "classic": ("classic",), "sb": ("sb",)}[detector]
    for name in order:
        if name == "sb":
            flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
            found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=flags)
            if found and corners is not None and len(corners) == board.n_corners:
                uv = corners.reshape(-1, 2).astype(float)
                return Detection(source, True, size, uv, all_ids, "sb")
            continue
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
        if found and corners is not None:
            w = int(subpix_window)
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
            corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (w, w), (-1, -1), crit)
            uv = corners.reshape(-1, 2).astype(float)
            return Detection(source, True, size, uv, all_ids, "classic+subpix")
    return _failed(source, size, f"no board found ({', '.join(order)})")


def _expand(sources: Iterable[str | Path]) -> list[Path]:
    out: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir():
            files = sorted(
                f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES
            )
            if not files:
                raise InputError(f"{p}: folder holds no images or videos")
            out.extend(files)
        else:
            out.append(p)
    return out


def iter_frames(
    sources: Iterable[str | Path], *, every: int = 1
) -> Iterator[tuple[str, np.ndarray | None]]:
    """Yield ``(label, image)`` from image files, folders (sorted) and videos (every k-th frame).

    An unreadable file yields ``(path, None)`` rather than stopping the run.
    """
    import cv2

    if int(every) < 1:
        raise InputError(f"every must be >= 1, got {every}")
    for path in _expand(sources):
        if path.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                yield str(path), None
                continue
            i = 0
            try:
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    if i % int(every) == 0:
                        yield f"{path}#frame={i}", frame
                    i += 1
            finally:
                cap.release()
            if i == 0:
                yield str(path), None
        else:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
            yield str(path), img


def detect_sources(
    sources: Sequence[str | Path],
    board: Board,
    *,
    detector: str = "auto",
    subpix_window: int = 5,
    every: int = 1,
    progress: bool = False,
) -> list[Detection]:
    """Detect the board in every image of ``sources`` (files, folders, videos).

    Returns one :class:`Detection` per frame, in order, failed ones included. Images whose size
    differs from the first readable image are marked unusable.
    """
    from tqdm import tqdm

    frames = iter_frames(sources, every=every)
    out: list[Detection] = []
    first_size = None
    for label, img in tqdm(frames, desc="detect", unit="img", disable=not progress):
        if img is None:
            out.append(_failed(label, None, "unreadable"))
            continue
        size = (int(img.shape[1]), int(img.shape[0]))
        if first_size is None:
            first_size = size
        if size != first_size:
            msg = f"image size {size[0]}x{size[1]} differs from {first_size[0]}x{first_size[1]}"
            out.append(_failed(label, size, msg))
            continue
        out.append(
            detect_board(img, board, detector=detector, subpix_window=subpix_window, source=label)
        )
    return out


def summarize_detections(detections: Sequence[Detection]) -> str:
    """A few lines: how many views each detector found, and where none was found and why."""
    ok = [d for d in detections if d.ok]
    by = {}
    for d in ok:
        by[d.detector] = by.get(d.detector, 0) + 1
    lines = [f"board found in {len(ok)} of {len(detections)} images"]
    if by:
        lines.append("  by detector: " + ", ".join(f"{k} {v}" for k, v in sorted(by.items())))
    bad = [d for d in detections if not d.ok]
    if bad:
        lines.append("  not used:")
        lines.extend(f"    {d.source}: {d.reason}" for d in bad)
    return "\n".join(lines)
