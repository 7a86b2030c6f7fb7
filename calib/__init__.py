"""Camera calibration from chessboard and ChArUco views, with honest quality reports.

Detect the board (:func:`detect_sources`), solve (:func:`calibrate`), read the result
(:func:`format_report`, :func:`plot_report`) and write it (:func:`write_calibration`).
"""

from ._board import Board, parse_board
from ._detect import Detection, detect_board, detect_sources, iter_frames, summarize_detections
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

__all__ = [
    "MODELS",
    "Board",
    "Calibration",
    "Detection",
    "Outlier",
    "ViewResult",
    "calibrate",
    "detect_board",
    "detect_sources",
    "flags_for_model",
    "iter_frames",
    "parse_board",
    "parse_model",
    "plausibility_warnings",
    "select_model",
    "summarize_detections",
]
