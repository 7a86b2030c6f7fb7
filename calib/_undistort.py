"""Undistorting images with a calibrated camera (``cv2.getOptimalNewCameraMatrix``, ``remap``)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from poseflex_classic.camera import Camera

__all__ = ["undistort_files", "undistort_image", "undistorted_camera"]


def undistorted_camera(camera: Camera, *, alpha: float = 0.0, new_K=None) -> Camera:
    """The distortion-free camera that undistorted images are seen through.

    Parameters
    ----------
    camera : Camera
    alpha : float
        OpenCV's free scaling: 0 keeps only valid pixels, 1 keeps every source pixel.
    new_K : (3, 3) array_like, optional
        Use this camera matrix instead (``alpha`` is then ignored).
    """
    import cv2

    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if new_K is None:
        K, _ = cv2.getOptimalNewCameraMatrix(camera.K, camera.dist, camera.size, float(alpha))
    else:
        K = np.asarray(new_K, float)
        if K.shape != (3, 3):
            raise ValueError(f"new_K must have shape (3, 3), got {K.shape}")
    return Camera(K, np.zeros(5), camera.width, camera.height, camera.name + "_undistorted")


def undistort_image(image: np.ndarray, camera: Camera, *, alpha: float = 0.0, new_K=None):
    """Undistort one image; returns ``(image, undistorted camera)``."""
    import cv2

    img = np.asarray(image)
    if img.shape[:2] != camera.shape:
        raise ValueError(
            f"image is {img.shape[1]}x{img.shape[0]} but the camera is "
            f"{camera.width}x{camera.height}"
        )
    new = undistorted_camera(camera, alpha=alpha, new_K=new_K)
    m1, m2 = cv2.initUndistortRectifyMap(
        camera.K, camera.dist, None, new.K, camera.size, cv2.CV_32FC1
    )
    return cv2.remap(img, m1, m2, cv2.INTER_LINEAR), new


def undistort_files(
    sources: Sequence[str | Path],
    camera: Camera,
    out_dir,
    *,
    alpha: float = 0.0,
    new_K=None,
    progress: bool = False,
) -> tuple[list[Path], Camera]:
    """Undistort image files and folders into ``out_dir`` (same names).

    Unreadable images are listed on standard error and skipped; an image of another size than
    the camera's raises ``ValueError`` naming it.
    """
    import cv2
    from tqdm import tqdm

    from ._detect import IMAGE_SUFFIXES, _expand

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [p for p in _expand(sources) if p.suffix.lower() in IMAGE_SUFFIXES or not p.is_dir()]
    new = undistorted_camera(camera, alpha=alpha, new_K=new_K)
    m1, m2 = cv2.initUndistortRectifyMap(
        camera.K, camera.dist, None, new.K, camera.size, cv2.CV_32FC1
    )
    written = []
    for p in tqdm(files, desc="undistort", unit="img", disable=not progress):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
        if img is None:
            print(f"poseflex: warning: {p}: unreadable, skipped", file=sys.stderr)
            continue
        if img.shape[:2] != camera.shape:
            raise ValueError(
                f"{p}: image is {img.shape[1]}x{img.shape[0]} but the camera is "
                f"{camera.width}x{camera.height}"
            )
        dst = out / p.name
        cv2.imwrite(str(dst), cv2.remap(img, m1, m2, cv2.INTER_LINEAR))
        written.append(dst)
    return written, new
