"""Camera calibration from chessboard and ChArUco views, with honest quality reports.

Detect the board (:func:`detect_sources`), solve (:func:`calibrate`), read the result
(:func:`format_report`, :func:`plot_report`) and write it (:func:`write_calibration`).
"""

from __future__ import annotations

import importlib

# name -> private module; imported on first use so that `poseflex --help` stays light
_EXPORTS = {
    "Board": "._board",
    "Calibration": "._solve",
    "Detection": "._detect",
    "FORMATS": "._files",
    "MODELS": "._solve",
    "Outlier": "._solve",
    "ViewResult": "._solve",
    "board_image": "._print",
    "calibrate": "._solve",
    "detect_board": "._detect",
    "detect_sources": "._detect",
    "flags_for_model": "._solve",
    "format_report": "._report",
    "grid_coverage": "._report",
    "iter_frames": "._detect",
    "parse_board": "._board",
    "parse_model": "._solve",
    "plausibility_warnings": "._solve",
    "plot_report": "._report",
    "read_camera_file": "._files",
    "ros_coverage": "._report",
    "select_model": "._solve",
    "summarize_detections": "._detect",
    "undistort_files": "._undistort",
    "undistort_image": "._undistort",
    "undistorted_camera": "._undistort",
    "view_params": "._report",
    "write_board": "._print",
    "write_calibration": "._files",
}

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


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calib' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
