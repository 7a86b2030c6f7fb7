"""The flexible-arm scene: camera, ``T_cam_robot`` and arm geometry, and ``scene.yaml``.

``scene.yaml`` is read and written exactly as SPEC section 5 shows it; its ``camera`` path is
relative to the scene file. The default scene models an endoscope: 640x480, a wide-angle lens
with barrel distortion, and the arm leaving an instrument channel just below the lens, parallel
to the optical axis (so the robot's root tangent +x is the camera's +z).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..._yamlio import load_yaml_mapping
from ...camera import Camera, as_transform, read_camera, write_camera
from ...errors import InputError
from .arm import ArmConfig

__all__ = ["Scene", "default_scene", "read_scene", "write_scene"]

_ARM_KEYS = ("proximal_length", "segment_lengths", "tip_length", "radius")


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything fixed across the frames of a flexible-arm dataset.

    Parameters
    ----------
    camera : Camera
    T_cam_robot : (4, 4) array_like
        Robot frame to camera frame (mm).
    arm : ArmConfig
    """

    camera: Camera
    T_cam_robot: np.ndarray
    arm: ArmConfig

    def __post_init__(self) -> None:
        T = as_transform(self.T_cam_robot, "T_cam_robot").copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_cam_robot", T)

    def replace(self, **changes) -> Scene:
        kw = dict(camera=self.camera, T_cam_robot=self.T_cam_robot, arm=self.arm)
        kw.update(changes)
        return Scene(**kw)


def default_scene() -> Scene:
    """The built-in endoscope scene with the paper-like two-segment arm.

    Camera: 640x480, f = 300 px (about 94 degrees across), k1 = -0.22, k2 = 0.035 (barrel).
    The arm's root sits 4.5 mm below the optical centre and 2 mm in front of it; its root
    tangent is the optical axis; its bending plane at zero roll is the image's x-z plane.
    Arm: proximal 5 mm, segments 18 and 16 mm, tip 6 mm, radius 2 mm (SPEC's example).
    """
    camera = Camera.from_focal(300.0, 640, 480, dist=(-0.22, 0.035, 0.0, 0.0, 0.0), name="endoscope")
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # x_r -> z_c, y_r -> x_c
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.0, 4.5, 2.0]
    arm = ArmConfig(segment_lengths=(18.0, 16.0), proximal_length=5.0, tip_length=6.0, radius=2.0)
    return Scene(camera, T, arm)


def _fmt(x: float) -> str:
    return repr(float(x))


def write_scene(path, scene: Scene, *, camera_file: str = "camera.yaml", provenance: dict | None = None) -> Path:
    """Write ``scene.yaml`` (and the camera file beside it) in SPEC's layout.

    ``path`` is the scene file, or a folder to hold ``scene.yaml``.
    """
    path = Path(path)
    if path.suffix not in (".yaml", ".yml"):
        path = path / "scene.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_camera(path.parent / camera_file, scene.camera, provenance=provenance)
    rows = ", ".join("[" + ", ".join(_fmt(v) for v in row) + "]" for row in scene.T_cam_robot)
    a = scene.arm
    lines = []
    if provenance:
        lines += [f"# {k}: {v}" for k, v in provenance.items() if v is not None]
    lines += [
        f"camera: {camera_file}",
        f"T_cam_robot: [{rows}]",
        "arm:",
        f"  proximal_length: {_fmt(a.proximal_length)}",
        "  segment_lengths: [" + ", ".join(_fmt(v) for v in a.segment_lengths) + "]",
        f"  tip_length: {_fmt(a.tip_length)}",
        f"  radius: {_fmt(a.radius)}",
        f"  bend_limit: {_fmt(a.bend_limit)}",
        f"  yaw_limit: {_fmt(a.yaw_limit)}",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_scene(path) -> Scene:
    """Read a ``scene.yaml`` (or the ``scene.yaml`` in a folder).

    Raises
    ------
    ValueError
        Naming the file and the problem: unreadable, a missing key, a wrong shape.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "scene.yaml"
    doc = load_yaml_mapping(path, "scene", ("camera", "T_cam_robot", "arm"))
    arm_doc = doc["arm"]
    if not isinstance(arm_doc, dict):
        raise InputError(f"{path}: 'arm' must be a mapping")
    for key in ("segment_lengths", "radius"):
        if key not in arm_doc:
            raise InputError(f"{path}: missing key 'arm.{key}'")
    unknown = set(arm_doc) - set(_ARM_KEYS) - {"bend_limit", "yaw_limit"}
    if unknown:
        raise InputError(f"{path}: unknown key(s) in arm: {', '.join(sorted(unknown))}")
    camera = read_camera(path.parent / str(doc["camera"]))
    try:
        T = as_transform(doc["T_cam_robot"], "T_cam_robot")
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from exc
    try:
        kwargs = {k: arm_doc[k] for k in arm_doc}
        if not isinstance(kwargs["segment_lengths"], list):
            raise InputError("segment_lengths must be a list of lengths")
        arm = ArmConfig(**kwargs)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: arm: {exc}") from exc
    return Scene(camera, T, arm)
