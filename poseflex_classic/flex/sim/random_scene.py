"""Random flexible-arm scenes: arm, camera, lens and placement (``simulate flex --random-scene S``).

A user's arm and endoscope are unlike the built-in scene; estimators are tuned and judged on
scenes drawn here (issue 17). Every draw is uniform on its range:

- arm: 2 or 3 bending segments of 10-26 mm each, proximal part 2-8 mm, tip 3-8 mm, radius
  1.3-3 mm; joint limits at SPEC section 5's defaults (``write_scene`` does not record limits, so
  a dataset could not carry drawn ones);
- camera: focal length 250-600 px (square pixels), a 4:3 image from 640x480 to 800x600 in steps
  of 16 px, the principal point up to 10 px off the image centre on each axis, ``k1`` in
  [-0.35, 0.1] and ``k2`` in [-0.02, 0.12], ``k2`` drawn again until the lens is monotonic over
  the image (:func:`lens_monotonic_over_image`; barrel ``k1`` needs ``k2 >~ 0.45 k1^2`` on a wide
  image, so a fixed narrow ``k2`` range would not do);
- placement, as in :func:`~poseflex_classic.flex.model.scene.default_scene` (root 4.5 mm below
  the lens and 2 mm ahead of it): the root lies 5-16 mm from the optical centre, 0-4 mm ahead of
  it along the optical axis and the rest off the axis, at a random angle around it (the
  instrument channel); the bending plane at zero roll is tangential to that circle; the root
  tangent is tilted from the optical axis by up to 10 degrees about a random axis. So, as in
  the default scene, the root is outside the view and the arm enters from the image border.

A scene whose arm the camera does not see well (:func:`arm_in_view`: half the backbone in the
image, straight and in 90 % of twenty G3 poses) is drawn again, all of it: about half the draws,
mostly long focal lengths with the root far off the axis, so the accepted scenes lean to wide
lenses (median focal length about 370 px, a fifth above 450 px). Same ``rng`` seed, same scene, to the bit.
"""

from __future__ import annotations

import numpy as np

from ...camera import Camera, project_points_fast, transform_points
from ..model.arm import ArmConfig, arm_frames
from ..model.scene import Scene
from .simulate import sample_poses

__all__ = ["RANGES", "arm_in_view", "lens_monotonic_over_image", "random_scene", "visible_share"]

RANGES = {
    "proximal_length": (2.0, 8.0),
    "segment_length": (10.0, 26.0),
    "tip_length": (3.0, 8.0),
    "radius": (1.3, 3.0),
    "n_segments": (2, 3),
    "focal_px": (250.0, 600.0),
    "width": (640, 800),  # height = 3/4 width, width in steps of 16
    "principal_offset_px": 10.0,
    "k1": (-0.35, 0.1),
    "k2": (-0.02, 0.12),
    "root_ahead_mm": (0.0, 4.0),
    "root_distance_mm": (5.0, 16.0),
    "tilt_deg": 10.0,
}
MIN_VISIBLE = 0.5  # least share of the backbone inside the image for a pose to count as seen
MIN_SEEN_POSES = 0.9  # least share of the G3 test poses that must be seen
_NEAR_MM = 0.5
_MAX_TRIES = 200


def _rd(camera: Camera, r):
    """Distorted normalised radius of undistorted radius ``r`` (radial terms only)."""
    k = np.zeros(8)
    k[: min(8, camera.dist.size)] = camera.dist[:8]
    r2 = np.asarray(r, dtype=float) ** 2
    num = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
    den = 1 + k[5] * r2 + k[6] * r2**2 + k[7] * r2**3
    return np.sqrt(r2) * num / den


def lens_monotonic_over_image(camera: Camera, *, margin: float = 1.05) -> bool:
    """True when the radial distortion is monotonic out to beyond the image's corners.

    The lens is monotonic up to :meth:`Camera.max_valid_radius` (undistorted); the distorted
    radius it reaches there must exceed the corners' distorted radius ``(u - cx) / fx, ...``
    by ``margin``, so every pixel has exactly one ray.

    Examples
    --------
    >>> lens_monotonic_over_image(Camera.from_focal(300.0, 640, 480, dist=(-0.22, 0.035, 0, 0, 0)))
    True
    >>> lens_monotonic_over_image(Camera.from_focal(250.0, 800, 600, dist=(-0.35, 0.0, 0, 0, 0)))
    False
    """
    W, H = camera.size
    u = np.array([-0.5, W - 0.5]) - camera.cx
    v = np.array([-0.5, H - 0.5]) - camera.cy
    corner = np.hypot(np.abs(u).max() / camera.fx, np.abs(v).max() / camera.fy)
    r_valid = camera.max_valid_radius()
    return bool(_rd(camera, r_valid) >= margin * corner)


def _test_poses(n_segments: int) -> np.ndarray:
    """Poses the view is checked on: the straight arm, then twenty G3 poses (a fixed seed)."""
    return np.concatenate([np.zeros((1, n_segments + 2)), sample_poses("G3", 20, n_segments, rng=12345)])


def visible_share(scene: Scene, poses) -> np.ndarray:
    """Share of the backbone seen in the image on each pose, shape ``(N,)``.

    A backbone point (every 0.5 mm) is seen when it lies in front of the camera, within the
    lens's monotonic radius, and projects inside the image.
    """
    cam = scene.camera
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    s = np.linspace(0.0, scene.arm.length, max(int(scene.arm.length / 0.5), 2) + 1)
    r_valid = 0.98 * cam.max_valid_radius()
    out = np.zeros(len(poses))
    for i, q in enumerate(poses):
        P, _ = arm_frames(scene.arm, q, s)
        Pc = transform_points(scene.T_cam_robot, P)
        z = Pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (z > _NEAR_MM) & (np.hypot(Pc[:, 0], Pc[:, 1]) / z < r_valid)
        if ok.any():
            uv = project_points_fast(cam, Pc[ok])
            inside = (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
            out[i] = np.count_nonzero(inside) / len(s)
    return out


def arm_in_view(scene: Scene, *, min_visible: float = MIN_VISIBLE, min_seen: float = MIN_SEEN_POSES) -> bool:
    """True when the camera sees the arm: at least ``min_visible`` of the backbone
    (:func:`visible_share`) of the straight arm and of ``min_seen`` of twenty G3 poses (a
    strongly bent arm may leave the view now and then; the default scene sees all twenty).

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> arm_in_view(default_scene())
    True
    """
    share = visible_share(scene, _test_poses(scene.arm.n_segments))
    return bool(share[0] >= min_visible and np.mean(share[1:] >= min_visible) >= min_seen)


def _rotation(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _draw_camera(rng, name: str) -> Camera:
    R = RANGES
    width = int(16 * rng.integers(R["width"][0] // 16, R["width"][1] // 16 + 1))
    height = 3 * width // 4
    f = rng.uniform(*R["focal_px"])
    off = rng.uniform(-R["principal_offset_px"], R["principal_offset_px"], 2)
    K = np.array([[f, 0.0, (width - 1) / 2 + off[0]], [0.0, f, (height - 1) / 2 + off[1]], [0.0, 0.0, 1.0]])
    k1 = rng.uniform(*R["k1"])
    for _ in range(_MAX_TRIES):
        cam = Camera(K, (k1, rng.uniform(*R["k2"]), 0.0, 0.0, 0.0), width, height, name)
        if lens_monotonic_over_image(cam):
            return cam
    raise RuntimeError("no monotonic k2 found")  # pragma: no cover - k2 = 0.12 always is


def _draw_placement(rng) -> np.ndarray:
    R = RANGES
    phi = rng.uniform(-np.pi, np.pi)  # where the channel sits around the lens (0: below)
    d = rng.uniform(*R["root_distance_mm"])
    ahead = rng.uniform(*R["root_ahead_mm"])
    rho = np.sqrt(d * d - ahead * ahead)  # the channel's distance from the optical axis
    tilt = np.radians(rng.uniform(0.0, R["tilt_deg"]))
    tilt_dir = rng.uniform(-np.pi, np.pi)
    # the default scene's frame: x_r -> z_c, y_r -> x_c, root below the lens (+y_c)
    R0 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    Rz = _rotation([0.0, 0.0, 1.0], phi)
    Rt = _rotation([np.cos(tilt_dir), np.sin(tilt_dir), 0.0], tilt)
    T = np.eye(4)
    T[:3, :3] = Rt @ Rz @ R0
    T[:3, 3] = Rz @ np.array([0.0, rho, ahead])
    return T


def _draw_arm(rng, n_segments: int | None) -> ArmConfig:
    R = RANGES
    n = int(rng.integers(R["n_segments"][0], R["n_segments"][1] + 1)) if n_segments is None else int(n_segments)
    return ArmConfig(
        segment_lengths=tuple(rng.uniform(*R["segment_length"], n)),
        proximal_length=rng.uniform(*R["proximal_length"]),
        tip_length=rng.uniform(*R["tip_length"]),
        radius=rng.uniform(*R["radius"]),
    )


def random_scene(rng=None, *, n_segments: int | None = None, name: str = "random") -> Scene:
    """A random scene (see the module docstring for every range).

    Parameters
    ----------
    rng : int, Generator or None
        Passed to ``np.random.default_rng``; the same seed gives the same scene.
    n_segments : {2, 3}, optional
        Fix the number of bending segments (by default 2 or 3, equally likely).
    name : str
        The camera's name (written into ``camera.yaml``).

    Examples
    --------
    >>> s = random_scene(7)
    >>> s.arm.n_segments in (2, 3), 250 <= s.camera.fx <= 600
    (True, True)
    >>> bool(np.array_equal(random_scene(7).T_cam_robot, s.T_cam_robot))
    True
    """
    if n_segments is not None and int(n_segments) not in (2, 3):
        raise ValueError(f"n_segments must be 2, 3 or None, got {n_segments!r}")
    rng = np.random.default_rng(rng)
    for _ in range(_MAX_TRIES):
        scene = Scene(_draw_camera(rng, name), _draw_placement(rng), _draw_arm(rng, n_segments))
        if arm_in_view(scene):
            return scene
    raise RuntimeError(f"no scene with the arm in view in {_MAX_TRIES} draws")  # pragma: no cover
