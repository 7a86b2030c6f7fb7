"""The serial arm with ArUco markers: the robot model and ``robot.yaml`` (SPEC sections 4-5).

A :class:`Robot` is data: a standard DH table, a tool transform, the camera, the camera-to-base
transform where it is known, the ArUco dictionary and the markers, each fixed to a link
(link 0 is the base, link i the DH frame after joint i).

``robot.yaml`` is read and written exactly as SPEC section 5 shows it. One addition, optional and
written only where set: per DH row, ``q_min`` and ``q_max`` (radians), the joint limits the
chain fit respects; absent, a joint is free in [-pi, pi].

The default model (:func:`default_robot`) is the serial-arm paper's 3-joint desk arm. The paper
gives the camera (1280x960, fx = fy = 1014.35, k1 -0.3184, k2 0.1718, p1 -0.0086, p2 0.0024,
about 70 cm away) and the marker layout (10 mm DICT_4X4_50; ids 0-2 on joint 1, 3-4 on joint 2,
5 on the end effector); the link lengths below are **our assumption** for a small desk arm:
base-to-shoulder height 60 mm, upper arm 80 mm, forearm 70 mm, a 30 mm gripper (the tool).
We add two base markers (ids 6, 7) so that ``T_cam_base`` can be measured in every frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .._yamlio import load_yaml_mapping
from ..camera import Camera, as_transform, read_camera, write_camera
from ..errors import InputError
from .dh import check_dh, fkine, fkine_links

__all__ = [
    "MarkerSpec",
    "Robot",
    "default_robot",
    "look_at",
    "marker_corners",
    "read_robot",
    "write_robot",
]

_DH_KEYS = ("a", "alpha", "d", "theta_offset")


def marker_corners(size: float) -> np.ndarray:
    """Corners of a square marker in its own frame, OpenCV's order (TL, TR, BR, BL), ``(4, 3)``.

    Examples
    --------
    >>> marker_corners(10.0)[0].tolist()
    [-5.0, 5.0, 0.0]
    """
    h = float(size) / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _dictionary_size(name: str) -> int:
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise InputError(f"unknown ArUco dictionary {name!r}")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(d.bytesList.shape[0])


@dataclass(frozen=True, eq=False)
class MarkerSpec:
    """One square marker fixed to a link.

    Parameters
    ----------
    id : int
        Its ArUco id.
    link : int
        0 for the base, i for the DH frame after joint i.
    size : float
        Side of the black square, mm.
    T_link_marker : (4, 4) array_like
        Marker frame (SPEC section 4: x right, y up, z out of the marker) to link frame.
    """

    id: int
    link: int
    size: float
    T_link_marker: np.ndarray

    def __post_init__(self) -> None:
        T = as_transform(self.T_link_marker, f"marker {self.id}: T_link_marker").copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_link_marker", T)
        if not float(self.size) > 0:
            raise InputError(f"marker {self.id}: size must be > 0 mm, got {self.size}")
        object.__setattr__(self, "size", float(self.size))

    @property
    def corners(self) -> np.ndarray:
        """Corners in the link frame, ``(4, 3)``."""
        c = marker_corners(self.size)
        return c @ self.T_link_marker[:3, :3].T + self.T_link_marker[:3, 3]


@dataclass(frozen=True, eq=False)
class Robot:
    """A serial arm with markers, everything ``robot.yaml`` holds.

    Parameters
    ----------
    camera : Camera
    dh : (n, 4) array_like
        Standard DH rows ``a, alpha, d, theta_offset`` (mm, radians).
    markers : sequence of MarkerSpec
    T_cam_base : (4, 4) array_like, optional
        Base frame to camera frame; None when it must be measured from base markers.
    tool : (4, 4) array_like, optional
        Last DH frame to end effector; identity when None.
    dictionary : str
        An OpenCV predefined dictionary name.
    q_min, q_max : (n,) array_like, optional
        Joint limits, radians (default -pi and pi).
    """

    camera: Camera
    dh: np.ndarray
    markers: tuple = ()
    T_cam_base: np.ndarray | None = None
    tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    dictionary: str = "DICT_4X4_50"
    q_min: np.ndarray | None = None
    q_max: np.ndarray | None = None

    def __post_init__(self) -> None:
        dh = check_dh(self.dh).copy()
        dh.setflags(write=False)
        object.__setattr__(self, "dh", dh)
        n = dh.shape[0]
        tool = as_transform(np.eye(4) if self.tool is None else self.tool, "tool").copy()
        tool.setflags(write=False)
        object.__setattr__(self, "tool", tool)
        if self.T_cam_base is not None:
            T = as_transform(self.T_cam_base, "T_cam_base").copy()
            T.setflags(write=False)
            object.__setattr__(self, "T_cam_base", T)
        lo = np.full(n, -np.pi) if self.q_min is None else np.asarray(self.q_min, dtype=float)
        hi = np.full(n, np.pi) if self.q_max is None else np.asarray(self.q_max, dtype=float)
        if lo.shape != (n,) or hi.shape != (n,):
            raise InputError(f"q_min and q_max must have shape ({n},)")
        if np.any(lo >= hi):
            j = int(np.argmax(lo >= hi)) + 1
            raise InputError(f"joint {j}: q_min {lo[j - 1]} is not below q_max {hi[j - 1]}")
        for a in (lo, hi):
            a.setflags(write=False)
        object.__setattr__(self, "q_min", lo)
        object.__setattr__(self, "q_max", hi)
        size = _dictionary_size(self.dictionary)
        markers = tuple(self.markers)
        seen: set[int] = set()
        for m in markers:
            if not isinstance(m, MarkerSpec):
                raise TypeError("markers must be MarkerSpec objects")
            if m.id in seen:
                raise InputError(f"marker id {m.id} is listed twice")
            seen.add(m.id)
            if not 0 <= m.id < size:
                raise InputError(
                    f"marker id {m.id} is not in {self.dictionary} (ids 0..{size - 1})"
                )
            if not 0 <= m.link <= n:
                raise InputError(
                    f"marker {m.id}: link {m.link} does not exist (0..{n} for {n} joints)"
                )
        object.__setattr__(self, "markers", markers)
        if self.T_cam_base is None and not any(m.link == 0 for m in markers):
            raise InputError("T_cam_base is not given and no marker is on the base (link 0)")

    @property
    def n_joints(self) -> int:
        return int(self.dh.shape[0])

    @property
    def marker_ids(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.markers)

    def marker(self, marker_id: int) -> MarkerSpec:
        for m in self.markers:
            if m.id == marker_id:
                return m
        raise KeyError(marker_id)

    def fkine(self, q) -> np.ndarray:
        """``T_base_ee`` for ``q`` of shape ``(n,)`` or ``(m, n)``."""
        return fkine(self.dh, q, self.tool)

    def fkine_links(self, q) -> np.ndarray:
        """``T_base_link`` for links 0..n (see :func:`poseflex_classic.markers.dh.fkine_links`)."""
        return fkine_links(self.dh, q)

    def ee_position(self, q) -> np.ndarray:
        """End-effector position in the base frame, mm, ``(3,)`` or ``(m, 3)``."""
        return self.fkine(q)[..., :3, 3]

    def replace(self, **changes) -> Robot:
        kw = {k: getattr(self, k) for k in self.__dataclass_fields__}
        kw.update(changes)
        return Robot(**kw)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_cam_world`` of an OpenCV camera at ``eye`` looking at ``target`` (x right, y down)."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    y = -up + (up @ z) * z
    if np.linalg.norm(y) < 1e-9:
        raise InputError("up must not be parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R_world_cam = np.column_stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R_world_cam.T
    T[:3, 3] = -R_world_cam.T @ eye
    return T


# marker orientations in the base frame at the home pose (columns: marker x, y, z)
_FRONT = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # faces -y, the camera
_LEFT = np.column_stack([[0, -1.0, 0], [0, 0, 1.0], [-1.0, 0, 0]])  # faces -x
_RIGHT = np.column_stack([[0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]])  # faces +x

#: Half the width of every link box of the default model and the renderer, mm.
LINK_HALF_WIDTH = 17.0
#: The default base box: x, y, z extents (mm), top face at z = 0.
BASE_SIZE = (130.0, 80.0, 45.0)


def default_robot(
    marker_size: float = 10.0, distance: float = 700.0, *, known_base: bool = False
) -> Robot:
    """The paper's 3-joint desk arm with its camera and markers.

    Parameters
    ----------
    marker_size : float
        Side of every marker, mm (the paper: 10).
    distance : float
        Camera to the arm's working centre, mm (the paper: about 700).
    known_base : bool
        Write ``T_cam_base`` into the model; otherwise it is measured from base markers 6, 7.

    Examples
    --------
    >>> r = default_robot()
    >>> r.n_joints, r.marker_ids, r.camera.size
    (3, (0, 1, 2, 3, 4, 5, 6, 7), (1280, 960))
    """
    cam = Camera(
        [[1014.35, 0.0, 639.5], [0.0, 1014.35, 479.5], [0.0, 0.0, 1.0]],
        [-0.3184, 0.1718, -0.0086, 0.0024, 0.0],
        1280,
        960,
        "paper_serial_arm",
    )
    dh = [[0.0, np.pi / 2, 60.0, 0.0], [80.0, 0.0, 0.0, 0.0], [70.0, 0.0, 0.0, 0.0]]
    tool = np.eye(4)
    tool[0, 3] = 30.0
    target = np.array([75.0, 0.0, 70.0])
    elev = np.deg2rad(15.0)
    eye = target + distance * np.array([0.0, -np.cos(elev), np.sin(elev)])
    T_cam_base = look_at(eye, target)
    links0 = fkine_links(dh, np.zeros(3))  # home pose: arm straight along +x at z = 60
    off = LINK_HALF_WIDTH + 0.5  # plates stand 0.5 mm proud of the link surface
    bx, by, bz = BASE_SIZE
    layout = [  # id, link, R_base_marker, position in the base frame at home
        (0, 1, _FRONT, (0.0, -off, 30.0)),
        (1, 1, _LEFT, (-off, 0.0, 30.0)),
        (2, 1, _RIGHT, (off, 0.0, 30.0)),
        (3, 2, _FRONT, (24.0, -off, 60.0)),
        (4, 2, _FRONT, (56.0, -off, 60.0)),
        (5, 3, _FRONT, (88.0, -off, 60.0)),
        (6, 0, _FRONT, (-bx / 2 + 24.0, -by / 2 - 0.5, -bz / 2)),
        (7, 0, _FRONT, (bx / 2 - 24.0, -by / 2 - 0.5, -bz / 2)),
    ]
    markers = []
    for mid, link, R, p in layout:
        T_base_marker = np.eye(4)
        T_base_marker[:3, :3] = R
        T_base_marker[:3, 3] = p
        if mid == 5:  # on the gripper, 15 mm before the end-effector point
            T_base_marker[0, 3] = 150.0 + 15.0
        T = np.linalg.inv(links0[link]) @ T_base_marker
        T[np.abs(T) < 1e-12] = 0.0
        markers.append(MarkerSpec(mid, link, marker_size, T))
    q_min = np.deg2rad([-90.0, -10.0, -150.0])
    q_max = np.deg2rad([90.0, 120.0, 10.0])
    return Robot(
        cam,
        dh,
        tuple(markers),
        T_cam_base if known_base else None,
        tool,
        "DICT_4X4_50",
        q_min,
        q_max,
    )


# --------------------------------------------------------------------------- files


def _fmt(x: float) -> str:
    return repr(float(x))


def _mat(T) -> str:
    return (
        "[" + ", ".join("[" + ", ".join(_fmt(v) for v in row) + "]" for row in np.asarray(T)) + "]"
    )


def write_robot(
    path, robot: Robot, *, camera_file: str = "camera.yaml", provenance: dict | None = None
) -> Path:
    """Write ``robot.yaml`` (and the camera file beside it) in SPEC's layout.

    ``path`` is the file, or a folder to hold ``robot.yaml``.
    """
    path = Path(path)
    if path.suffix not in (".yaml", ".yml"):
        path = path / "robot.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_camera(path.parent / camera_file, robot.camera, provenance=provenance)
    lines = [f"# {k}: {v}" for k, v in (provenance or {}).items()]
    lines.append(f"camera: {camera_file}")
    if robot.T_cam_base is not None:
        lines.append(f"T_cam_base: {_mat(robot.T_cam_base)}")
    lines.append("dh:")
    free = np.allclose(robot.q_min, -np.pi) and np.allclose(robot.q_max, np.pi)
    for i, row in enumerate(robot.dh):
        items = [f"{k}: {_fmt(v)}" for k, v in zip(_DH_KEYS, row, strict=True)]
        if not free:
            items += [f"q_min: {_fmt(robot.q_min[i])}", f"q_max: {_fmt(robot.q_max[i])}"]
        lines.append("  - {" + ", ".join(items) + "}")
    lines.append(f"tool: {_mat(robot.tool)}")
    lines.append(f"dictionary: {robot.dictionary}")
    lines.append("markers:")
    for m in robot.markers:
        head = f"id: {m.id}, link: {m.link}, size: {_fmt(m.size)}"
        lines.append(f"  - {{{head}, T_link_marker: {_mat(m.T_link_marker)}}}")
    path.write_text("\n".join(lines) + "\n")
    return path


def read_robot(path) -> Robot:
    """Read ``robot.yaml`` (or the ``robot.yaml`` in a folder).

    Raises
    ------
    ValueError
        One line naming the file and the problem: unreadable, a missing key, a wrong shape, or
        a model that contradicts itself (a marker id twice, a marker on a link that does not
        exist, no ``T_cam_base`` and no base marker, limits the wrong way round, ...).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "robot.yaml"
    doc = load_yaml_mapping(path, "robot", ("camera", "dh", "markers"))
    unknown = set(doc) - {"camera", "T_cam_base", "dh", "tool", "dictionary", "markers"}
    if unknown:
        raise InputError(f"{path}: unknown key(s): {', '.join(sorted(unknown))}")
    camera = read_camera(path.parent / str(doc["camera"]))
    try:
        rows = doc["dh"]
        if not isinstance(rows, list) or not rows:
            raise InputError("dh must be a non-empty list of {a, alpha, d, theta_offset}")
        dh, lo, hi = [], [], []
        for i, row in enumerate(rows, 1):
            if not isinstance(row, dict):
                raise InputError(f"dh row {i} must be a mapping")
            missing = [k for k in ("a", "alpha", "d") if k not in row]
            extra = set(row) - set(_DH_KEYS) - {"q_min", "q_max"}
            if missing or extra:
                raise InputError(f"dh row {i}: missing {missing} / unknown {sorted(extra)}")
            dh.append(
                [
                    float(row["a"]),
                    float(row["alpha"]),
                    float(row["d"]),
                    float(row.get("theta_offset", 0.0)),
                ]
            )
            lo.append(float(row.get("q_min", -np.pi)))
            hi.append(float(row.get("q_max", np.pi)))
        markers = []
        if not isinstance(doc["markers"], list):
            raise InputError("markers must be a list of {id, link, size, T_link_marker}")
        for j, m in enumerate(doc["markers"], 1):
            if not isinstance(m, dict) or not {"id", "link", "size", "T_link_marker"} <= set(m):
                raise InputError(f"marker entry {j} needs id, link, size and T_link_marker")
            markers.append(
                MarkerSpec(int(m["id"]), int(m["link"]), float(m["size"]), m["T_link_marker"])
            )
        return Robot(
            camera,
            np.array(dh),
            tuple(markers),
            doc.get("T_cam_base"),
            doc.get("tool"),
            str(doc.get("dictionary", "DICT_4X4_50")),
            np.array(lo),
            np.array(hi),
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: {exc}") from exc
