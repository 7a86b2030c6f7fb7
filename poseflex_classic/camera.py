"""Pinhole camera with OpenCV distortion, rigid transforms, and camera files.

Conventions (SPEC sections 1, 2 and 5): the camera frame is OpenCV's (x right, y down,
z forward); pixel (u, v) has the centre of the top-left pixel at (0, 0); lengths are mm.
``T_cam_robot`` is a 4x4 matrix mapping robot-frame points into the camera frame,
``p_c = R p_r + t``.

Camera files are ROS ``camera_info`` YAML (written by default) or OpenCV FileStorage YAML;
:func:`read_camera` tells them apart by their content.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from ._version import __version__
from .errors import InputError

__all__ = [
    "Camera",
    "as_transform",
    "invert_transform",
    "project_points",
    "project_points_fast",
    "read_camera",
    "transform_points",
    "undistort_points",
    "write_camera",
]

_DIST_LENGTHS = (4, 5, 8, 12, 14)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics of a pinhole camera with OpenCV distortion.

    Parameters
    ----------
    K : (3, 3) array_like
        Camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    dist : (k,) array_like
        OpenCV distortion coefficients ``k1, k2, p1, p2[, k3[, k4, k5, k6]]``, k in 4, 5, 8.
    width, height : int
        Image size in pixels.
    name : str
        A label written into camera files.

    Examples
    --------
    >>> cam = Camera.from_focal(300.0, 640, 480)
    >>> cam.fx, cam.cx, cam.cy
    (300.0, 319.5, 239.5)
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 640
    height: int = 480
    name: str = "camera"

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3):
            raise InputError(f"K must have shape (3, 3), got {K.shape}")
        if not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
            raise InputError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        dist = np.asarray(self.dist, dtype=float).ravel()
        if dist.size not in _DIST_LENGTHS:
            raise InputError(f"dist must have 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InputError(f"width and height must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(K)) or not np.all(np.isfinite(dist)):
            raise InputError("K and dist must be finite")
        object.__setattr__(self, "K", _frozen(K))
        object.__setattr__(self, "dist", _frozen(dist))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def from_focal(
        cls, f_px: float, width: int, height: int, dist=(0, 0, 0, 0, 0), name: str = "camera"
    ) -> Camera:
        """A camera with square pixels and the principal point at the image centre."""
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
        return cls(np.array([[f_px, 0, cx], [0, f_px, cy], [0, 0, 1.0]]), dist, width, height, name)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` as OpenCV wants it."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the shape of an image from this camera."""
        return (self.height, self.width)

    def replace(self, **changes) -> Camera:
        """A copy with some fields changed."""
        kw = dict(K=self.K, dist=self.dist, width=self.width, height=self.height, name=self.name)
        kw.update(changes)
        return Camera(**kw)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.size == other.size
            and self.name == other.name
            and np.array_equal(self.K, other.K)
            and np.array_equal(self.dist, other.dist)
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        d = ", ".join(f"{v:.4g}" for v in self.dist)
        return (
            f"Camera({self.width}x{self.height}, fx={self.fx:.2f}, fy={self.fy:.2f}, "
            f"cx={self.cx:.2f}, cy={self.cy:.2f}, dist=[{d}], name={self.name!r})"
        )

    def max_valid_radius(self, r_max: float = 5.0) -> float:
        """Largest undistorted normalised radius up to which the radial distortion is monotonic.

        Beyond it OpenCV's polynomial folds back, so points there would land inside the image by
        mistake; renderers discard them.
        """
        k = np.zeros(8)
        k[: min(8, self.dist.size)] = self.dist[:8]
        k1, k2, _, _, k3, k4, k5, k6 = k
        r = np.linspace(1e-3, r_max, 4000)
        r2 = r * r
        num = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        den = 1 + k4 * r2 + k5 * r2**2 + k6 * r2**3
        rd = r * num / den
        bad = np.nonzero((np.diff(rd) <= 0) | (den[1:] <= 0))[0]
        return float(r[bad[0]]) if bad.size else float(r_max)


def as_transform(T, name: str = "T") -> np.ndarray:
    """Check and convert a rigid transform to a float (4, 4) array.

    Raises
    ------
    ValueError
        If ``T`` is not 4x4, its last row is not ``[0, 0, 0, 1]`` or its rotation is not proper.
    """
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a 4x4 matrix of numbers") from exc
    if T.shape != (4, 4):
        raise InputError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be finite")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{name} must have last row [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"{name} must have a proper rotation in its top-left 3x3 block")
    return T


def invert_transform(T) -> np.ndarray:
    """Inverse of a rigid transform: ``T_b_a`` from ``T_a_b``."""
    T = np.asarray(T, dtype=float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_points(T, points) -> np.ndarray:
    """Apply a rigid transform to points of shape ``(..., 3)``."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def project_points(camera: Camera, points, T_cam_points=None) -> np.ndarray:
    """Project 3D points to distorted pixels through ``cv2.projectPoints``.

    Parameters
    ----------
    camera : Camera
    points : (N, 3) array_like
        Points in the camera frame, or in the frame that ``T_cam_points`` maps into it (mm).
    T_cam_points : (4, 4) array_like, optional
        Transform from the points' frame to the camera frame.

    Returns
    -------
    uv_px : (N, 2) ndarray
        Pixel coordinates. Points at or behind the camera (z <= 0) give NaN.

    Examples
    --------
    >>> cam = Camera.from_focal(100.0, 64, 48)
    >>> project_points(cam, [[0.0, 0.0, 10.0], [1.0, 0.0, 10.0]]).round(3).tolist()
    [[31.5, 23.5], [41.5, 23.5]]
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must have shape (N, 3), got {p.shape}")
    if T_cam_points is not None:
        p = transform_points(T_cam_points, p)
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    uv, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist)
    uv = uv.reshape(-1, 2)
    uv[p[:, 2] <= 0] = np.nan
    return uv


def project_points_fast(camera: Camera, points_cam) -> np.ndarray:
    """The distortion model of ``cv2.projectPoints`` in numpy, for the renderer's hot loop.

    Same result as :func:`project_points` (to rounding) for cameras with up to eight
    coefficients ``k1, k2, p1, p2, k3, k4, k5, k6``, about ten times faster on many points
    because it computes no Jacobians; other models fall back to OpenCV. Points need z > 0.
    Takes points of shape ``(..., 3)`` and returns pixels of shape ``(..., 2)``.
    """
    p = np.asarray(points_cam, dtype=float)
    if camera.dist.size > 8:
        return project_points(camera, p.reshape(-1, 3)).reshape(*p.shape[:-1], 2)
    k = np.zeros(8)
    k[: camera.dist.size] = camera.dist
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    x = p[..., 0] / p[..., 2]
    y = p[..., 1] / p[..., 2]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = camera.K
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)  # OpenCV ignores skew


def undistort_points(camera: Camera, uv_px) -> np.ndarray:
    """Normalised image coordinates ``(x/z, y/z)`` of distorted pixels, shape ``(N, 2)``."""
    uv = np.asarray(uv_px, dtype=float)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(f"uv_px must have shape (N, 2), got {uv.shape}")
    if uv.shape[0] == 0:
        return np.zeros((0, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist, None, None, None, crit)
    return xy.reshape(-1, 2)


# --------------------------------------------------------------------------- files


def _provenance_lines(provenance: dict | None) -> list[str]:
    info = {
        "written_by": f"poseflex-classic {__version__}",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if provenance:
        info.update(provenance)
    return [f"# {k}: {v}" for k, v in info.items() if v is not None]


def _ros_matrix(a: np.ndarray) -> dict:
    a = np.atleast_2d(np.asarray(a, dtype=float))
    return {"rows": a.shape[0], "cols": a.shape[1], "data": [float(x) for x in a.ravel()]}


def write_camera(path, camera: Camera, *, format: str = "ros", provenance: dict | None = None) -> Path:
    """Write a camera file.

    Parameters
    ----------
    path : str or Path
    camera : Camera
    format : {'ros', 'opencv'}
        ROS ``camera_info`` YAML (default) or OpenCV FileStorage YAML.
    provenance : dict, optional
        Extra ``key: value`` facts recorded as comments; the tool version and the date are
        recorded unless given as None (reproducible outputs pass ``{"date": None}``).
    """
    path = Path(path)
    if format == "ros":
        model = "rational_polynomial" if camera.dist.size >= 8 else "plumb_bob"
        P = np.hstack([camera.K, np.zeros((3, 1))])
        doc = {
            "image_width": camera.width,
            "image_height": camera.height,
            "camera_name": camera.name,
            "camera_matrix": _ros_matrix(camera.K),
            "distortion_model": model,
            "distortion_coefficients": _ros_matrix(camera.dist.reshape(1, -1)),
            "rectification_matrix": _ros_matrix(np.eye(3)),
            "projection_matrix": _ros_matrix(P),
        }
        body = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=1000)
        path.write_text("\n".join(_provenance_lines(provenance)) + "\n" + body)
    elif format == "opencv":
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise InputError(f"{path}: cannot open for writing")
        for line in _provenance_lines(provenance):
            fs.writeComment(line[2:])
        fs.write("image_width", camera.width)
        fs.write("image_height", camera.height)
        fs.write("camera_name", camera.name)
        fs.write("camera_matrix", camera.K)
        fs.write("distortion_coefficients", camera.dist.reshape(1, -1))
        fs.release()
    else:
        raise InputError(f"format must be 'ros' or 'opencv', got {format!r}")
    return path


def _matrix_from_ros(doc: dict, key: str, path) -> np.ndarray:
    m = doc.get(key)
    if not isinstance(m, dict) or not {"rows", "cols", "data"} <= set(m):
        raise InputError(f"{path}: '{key}' must be a mapping with rows, cols and data")
    data = np.asarray(m["data"], dtype=float)
    if data.size != int(m["rows"]) * int(m["cols"]):
        raise InputError(f"{path}: '{key}' has {data.size} values for {m['rows']}x{m['cols']}")
    return data.reshape(int(m["rows"]), int(m["cols"]))


def _read_opencv_camera(path: Path, image_size) -> Camera:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise InputError(f"{path}: not a readable OpenCV FileStorage file")
    try:
        K = fs.getNode("camera_matrix").mat()
        dnode = fs.getNode("distortion_coefficients")
        if dnode.empty():
            dnode = fs.getNode("dist_coeffs")
        dist = dnode.mat() if not dnode.empty() else np.zeros(5)
        w = fs.getNode("image_width").real()
        h = fs.getNode("image_height").real()
        size_node = fs.getNode("image_size")
        if (not w or not h) and not size_node.empty():
            size = size_node.mat()
            if size is not None and size.size == 2:
                w, h = float(size.ravel()[0]), float(size.ravel()[1])
        name_node = fs.getNode("camera_name")
        name = name_node.string() if not name_node.empty() else path.stem
    finally:
        fs.release()
    if K is None:
        raise InputError(f"{path}: no camera_matrix")
    if dist is None:
        dist = np.zeros(5)
    if (not w or not h) and image_size is not None:
        w, h = image_size
    if not w or not h:
        raise InputError(f"{path}: image_width and image_height are required (or pass image_size)")
    try:
        return Camera(K, np.asarray(dist).ravel(), int(w), int(h), name or path.stem)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from exc


def read_camera(path, *, image_size: tuple[int, int] | None = None) -> Camera:
    """Read a ROS ``camera_info`` YAML or an OpenCV FileStorage YAML camera file.

    Parameters
    ----------
    path : str or Path
    image_size : (width, height), optional
        Used only where an OpenCV file does not record the image size.

    Raises
    ------
    ValueError
        Naming the file and what is wrong with it.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read camera file ({exc.strerror or exc})") from exc
    if text.lstrip().startswith("%YAML") or "!!opencv-matrix" in text:
        return _read_opencv_camera(path, image_size)
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a mapping of camera_info keys")
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in doc:
            raise InputError(f"{path}: missing key '{key}'")
    K = _matrix_from_ros(doc, "camera_matrix", path)
    dist = (
        _matrix_from_ros(doc, "distortion_coefficients", path).ravel()
        if "distortion_coefficients" in doc
        else np.zeros(5)
    )
    try:
        return Camera(
            K, dist, int(doc["image_width"]), int(doc["image_height"]), str(doc.get("camera_name", path.stem))
        )
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from exc
