"""Camera calibration from chessboard and ChArUco views, with honest quality reports.

Detect the board (:func:`detect_sources`), solve (:func:`calibrate`), read the result
(:func:`format_report`, :func:`plot_report`) and write it (:func:`write_calibration`).
How far to trust it: :func:`projection_uncertainty` (one-sigma projection uncertainty over the
image from the full covariance of the intrinsics, :func:`intrinsics_covariance`),
:func:`uncertain_region` and :func:`suggest_next_view`; two lens models compared by
:func:`camera_difference`.
"""

from __future__ import annotations

import importlib

# name -> private module; imported on first use so that `poseflex --help` stays light
_EXPORTS = {
    "Board": "._board",
    "Calibration": "._solve",
    "CameraDiff": "._compare",
    "Detection": "._detect",
    "FORMATS": "._files",
    "IntrinsicsCovariance": "._uncertainty",
    "MODELS": "._solve",
    "Outlier": "._solve",
    "UncertainRegion": "._uncertainty",
    "UncertaintyMap": "._uncertainty",
    "ViewResult": "._solve",
    "ViewSuggestion": "._uncertainty",
    "board_image": "._print",
    "calibrate": "._solve",
    "camera_difference": "._compare",
    "corner_cell_gaps": "._uncertainty",
    "detect_board": "._detect",
    "detect_sources": "._detect",
    "flags_for_model": "._solve",
    "format_report": "._report",
    "grid_coverage": "._report",
    "intrinsics_covariance": "._uncertainty",
    "iter_frames": "._detect",
    "lens_displacement": "._compare",
    "parse_board": "._board",
    "parse_model": "._solve",
    "plausibility_warnings": "._solve",
    "plot_camera_diff": "._compare",
    "plot_report": "._report",
    "plot_uncertainty": "._report",
    "predicted_max_sigma": "._uncertainty",
    "projection_covariance": "._uncertainty",
    "projection_uncertainty": "._uncertainty",
    "read_camera_file": "._files",
    "ros_coverage": "._report",
    "select_model": "._solve",
    "suggest_next_view": "._uncertainty",
    "summarize_detections": "._detect",
    "uncertain_region": "._uncertainty",
    "undistort_files": "._undistort",
    "undistort_image": "._undistort",
    "undistorted_camera": "._undistort",
    "view_params": "._report",
    "write_board": "._print",
    "write_calibration": "._files",
    "write_uncertainty_csv": "._uncertainty",
}

__all__ = [
    "FORMATS",
    "MODELS",
    "Board",
    "Calibration",
    "CameraDiff",
    "Detection",
    "IntrinsicsCovariance",
    "Outlier",
    "UncertainRegion",
    "UncertaintyMap",
    "ViewResult",
    "ViewSuggestion",
    "board_image",
    "calibrate",
    "camera_difference",
    "corner_cell_gaps",
    "detect_board",
    "detect_sources",
    "flags_for_model",
    "format_report",
    "grid_coverage",
    "intrinsics_covariance",
    "iter_frames",
    "lens_displacement",
    "parse_board",
    "parse_model",
    "plausibility_warnings",
    "plot_camera_diff",
    "plot_report",
    "plot_uncertainty",
    "predicted_max_sigma",
    "projection_covariance",
    "projection_uncertainty",
    "read_camera_file",
    "ros_coverage",
    "select_model",
    "suggest_next_view",
    "summarize_detections",
    "uncertain_region",
    "undistort_files",
    "undistort_image",
    "undistorted_camera",
    "view_params",
    "write_board",
    "write_calibration",
    "write_uncertainty_csv",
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
