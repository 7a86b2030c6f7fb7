"""Calibration files: ROS ``camera_info`` YAML (default), OpenCV FileStorage YAML and JSON.

ROS and OpenCV files are written by :func:`poseflex_classic.camera.write_camera`, with the
calibration's provenance as comments (tool version, date, board, flags, model, RMS, standard
deviations, images used). JSON carries the same facts as a ``provenance`` object.
:func:`read_camera_file` reads all three, telling them apart by their content.
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path

import numpy as np

from poseflex_classic._version import __version__
from poseflex_classic.camera import Camera, read_camera, write_camera
from poseflex_classic.errors import InputError

from ._solve import Calibration

__all__ = ["FORMATS", "calibration_provenance", "read_camera_file", "write_calibration"]

FORMATS = ("ros", "opencv", "json")


def calibration_provenance(cal: Calibration, command: str | None = None) -> dict:
    """What produced a calibration, as ``key: value`` text facts."""
    used = [v.source for v in cal.views]
    info = {
        "board": cal.board.spec,
        "model": cal.model_name,
        "flags": cal.flags,
        "release_object": cal.release_object,
        "rms_px": round(cal.rms_px, 5),
        "std": ", ".join(f"{k}={v:.4g}" for k, v in cal.std.items()),
        "views_used": len(used),
        "images_used": ", ".join(used),
    }
    if cal.covariance is not None:
        from ._uncertainty import projection_uncertainty, uncertain_region

        umap = projection_uncertainty(cal, covariance=cal.covariance)
        region = uncertain_region(umap, cal.uncertainty_threshold_px)
        info["corner_noise_px"] = round(cal.covariance.noise_px, 5)
        info["projection_uncertainty"] = (
            "one sigma, camera frame held fixed, full covariance of the intrinsics: median "
            f"{np.median(umap.sigma_px):.3f} px, largest {umap.max_sigma_px:.3f} px"
        )
        info["uncertain_region"] = region.describe()
        if region:
            info["uncertainty_warning"] = (
                f"do not trust this lens model to {cal.uncertainty_threshold_px:.2f} px in the "
                "region above; add views whose corners reach it"
            )
    if cal.rejected:
        info["images_rejected"] = "; ".join(f"{s} ({r})" for s, r in cal.rejected)
    if cal.warnings:
        info["warnings"] = "; ".join(cal.warnings)
    if command:
        info["command"] = command
    return info


def write_calibration(
    path, cal: Calibration | Camera, *, format: str = "ros", command: str | None = None
) -> Path:
    """Write a camera file with provenance.

    Parameters
    ----------
    path : str or Path
    cal : Calibration or Camera
        A bare camera gets only the tool version and the date.
    format : {'ros', 'opencv', 'json'}
    command : str, optional
        The command line that produced it.
    """
    if format not in FORMATS:
        raise InputError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    path = Path(path)
    if isinstance(cal, Calibration):
        camera, prov = cal.camera, calibration_provenance(cal, command)
    elif isinstance(cal, Camera):
        camera, prov = cal, ({"command": command} if command else {})
    else:
        raise InputError(f"cal must be a Calibration or a Camera, got {type(cal).__name__}")
    if format in ("ros", "opencv"):
        return write_camera(path, camera, format=format, provenance=prov)
    doc = {
        "image_width": camera.width,
        "image_height": camera.height,
        "camera_name": camera.name,
        "camera_matrix": camera.K.tolist(),
        "distortion_model": "rational_polynomial" if camera.dist.size >= 8 else "plumb_bob",
        "distortion_coefficients": camera.dist.tolist(),
        "provenance": {
            "written_by": f"poseflex-classic {__version__}",
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            **prov,
        },
    }
    if isinstance(cal, Calibration):
        doc["provenance"]["images_used"] = [v.source for v in cal.views]
        doc["std"] = cal.std
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def read_camera_file(path, *, image_size: tuple[int, int] | None = None) -> Camera:
    """Read a camera from ROS YAML, OpenCV FileStorage YAML or the JSON of this package.

    Raises
    ------
    ValueError
        Naming the file and what is wrong.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read camera file ({exc.strerror or exc})") from exc
    if not text.lstrip().startswith("{"):
        return read_camera(path, image_size=image_size)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in doc:
            raise InputError(f"{path}: missing key '{key}'")
    try:
        return Camera(
            np.asarray(doc["camera_matrix"], float),
            np.asarray(doc.get("distortion_coefficients", np.zeros(5)), float),
            int(doc["image_width"]),
            int(doc["image_height"]),
            str(doc.get("camera_name", path.stem)),
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: {exc}") from exc
