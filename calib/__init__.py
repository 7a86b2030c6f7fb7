"""Camera calibration from chessboard and ChArUco views, with honest quality reports.

Detect the board (:func:`detect_sources`), solve (:func:`calibrate`), read the result
(:func:`format_report`, :func:`plot_report`) and write it (:func:`write_calibration`).
"""

from ._board import Board, parse_board
from ._detect import Detection, detect_board, detect_sources, iter_frames, summarize_detections
from ._files import FORMATS, read_camera_file, write_calibration
from ._print import board_image, write_board
from ._report import format_report, grid_coverage, plot_report, ros_coverage, view_params
from ._solve import (
    MODELS,
    Calibration,
    Outlier,
    ViewResult,
    calibrate,
    flags_for_model,
    parse_model,
    plausibility_warnings,
    select_model,
)
from ._undistort import undistort_files, undistort_image, undistorted_camera

__all__ = [
    "FORMATS",
    "MODELS",
    "Board",
    "Calibration",
    "Detection",
    "Outlier",
    "ViewResult",
    "board_image",
    "calibrate",
    "detect_board",
    "detect_sources",
    "flags_for_model",
    "format_report",
    "grid_coverage",
    "iter_frames",
    "parse_board",
    "parse_model",
    "plausibility_warnings",
    "plot_report",
    "read_camera_file",
    "ros_coverage",
    "select_model",
    "summarize_detections",
    "undistort_files",
    "undistort_image",
    "undistorted_camera",
    "view_params",
    "write_board",
    "write_calibration",
]
