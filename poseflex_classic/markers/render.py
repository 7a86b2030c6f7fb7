"""A ray-cast renderer of the serial arm and its markers, the ground truth for ``simulate markers``.

Every pixel is cast back through the lens: its distorted position is undistorted (a per-camera
map of normalised coordinates, computed once with ``cv2.undistortPoints`` and interpolated at
sub-pixel positions with ``cv2.remap``), the ray is intersected with every planar face facing the
camera (link boxes, the base box, and each marker's white plate), the nearest hit wins (depth
order), and a marker plate looks up its ArUco bit pattern exactly where the ray lands.
``supersample`` x ``supersample`` rays per pixel are box-averaged. Then Gaussian blur, Gaussian
noise and 8-bit quantisation, all through ``rng``. Work is confined to the bounding boxes of the
faces, so a 1280x960 frame takes a few tens of milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera, transform_points
from .robot import BASE_SIZE, LINK_HALF_WIDTH, Robot

__all__ = ["PLATE_SCALE", "MarkerRenderer"]

#: A marker's white plate is this many times the marker's side.
PLATE_SCALE = 1.5

_MAP_CACHE: dict[tuple, np.ndarray] = {}


def normalised_map(camera: Camera) -> np.ndarray:
    """Undistorted normalised coordinates ``(x/z, y/z)`` of every pixel centre, ``(H, W, 2)``."""
    key = (camera.width, camera.height, tuple(camera.K.ravel()), tuple(camera.dist))
    if key not in _MAP_CACHE:
        u, v = np.meshgrid(
            np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float)
        )
        pts = np.stack([u, v], -1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(pts, camera.K, camera.dist, criteria=crit)
        if len(_MAP_CACHE) > 4:
            _MAP_CACHE.clear()
        _MAP_CACHE[key] = xy.reshape(camera.height, camera.width, 2).astype(np.float32)
    return _MAP_CACHE[key]


@dataclass(frozen=True)
class _Face:
    link: int
    T_link_face: np.ndarray  # face frame: z is the outward normal, the rectangle lies in x-y
    half_w: float
    half_h: float
    albedo: float
    marker: int = -1  # index into the texture list, -1 for a plain face
    marker_half: float = 0.0


def _frame_from_axes(x, y, origin) -> np.ndarray:
    T = np.eye(4)
    T[:3, 0], T[:3, 1] = x, y
    T[:3, 2] = np.cross(x, y)
    T[:3, 3] = origin
    return T


def _box_faces(link: int, T_link_box: np.ndarray, half, albedo: float) -> list[_Face]:
    """Six faces of a box with centre frame ``T_link_box`` and half extents ``half``."""
    R, c = T_link_box[:3, :3], T_link_box[:3, 3]
    faces = []
    for k in range(3):
        for sign in (1.0, -1.0):
            n = sign * R[:, k]
            i, j = (k + 1) % 3, (k + 2) % 3
            x, y = R[:, i], sign * R[:, j]
            faces.append(
                _Face(link, _frame_from_axes(x, y, c + n * half[k]), half[i], half[j], albedo)
            )
    return faces


def _segment_box(link: int, p0, p1, half_width: float, albedo: float) -> list[_Face]:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    e = p1 - p0
    length = np.linalg.norm(e)
    if length < 1e-9:
        return []
    e /= length
    axis = np.eye(3)[int(np.argmin(np.abs(e)))]
    u = axis - (axis @ e) * e
    u /= np.linalg.norm(u)
    T = _frame_from_axes(e, u, (p0 + p1) / 2)
    # extend each box by the half width so that neighbouring links overlap at the joints
    return _box_faces(link, T, (length / 2 + half_width, half_width, half_width), albedo)


class MarkerRenderer:
    """Render images of a :class:`Robot` with its markers.

    Parameters
    ----------
    robot : Robot
        Its ``T_cam_base`` is used unless ``T_cam_base`` is given.
    T_cam_base : (4, 4) array_like, optional
    supersample : int
        Rays per pixel along each axis.
    link_half_width : float
        Half the side of the square cross-section of the link boxes, mm.
    base_size : (3,) floats
        Extents of the base box (its top face at z = 0 of the base frame), mm.
    """

    def __init__(
        self,
        robot: Robot,
        *,
        T_cam_base=None,
        supersample: int = 3,
        link_half_width: float = LINK_HALF_WIDTH,
        base_size=BASE_SIZE,
    ) -> None:
        if T_cam_base is None:
            T_cam_base = robot.T_cam_base
        if T_cam_base is None:
            raise ValueError(
                "T_cam_base: the renderer needs the camera pose (robot.T_cam_base is None)"
            )
        if int(supersample) < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.robot = robot
        self.camera = robot.camera
        self.T_cam_base = np.asarray(T_cam_base, dtype=float)
        self.ss = int(supersample)
        self._map = normalised_map(self.camera)
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, robot.dictionary))
        cells = d.markerSize + 2
        self._cells = cells
        self._textures = []
        faces: list[_Face] = []
        bx, by, bz = base_size
        Tb = np.eye(4)
        Tb[:3, 3] = [0.0, 0.0, -bz / 2]
        faces += _box_faces(0, Tb, (bx / 2, by / 2, bz / 2), 0.55)
        dh = robot.dh
        for i in range(robot.n_joints):
            a, alpha, dd, _ = dh[i]
            ca, sa = np.cos(alpha), np.sin(alpha)
            Rx_inv = np.array([[1, 0, 0], [0, ca, sa], [0, -sa, ca]])  # Rx(-alpha)
            start = Rx_inv @ np.array([-a, 0.0, -dd])  # the previous origin, in frame i+1
            corner = Rx_inv @ np.array([-a, 0.0, 0.0])
            albedo = 0.75 if i % 2 == 0 else 0.62
            faces += _segment_box(i + 1, start, corner, link_half_width, albedo)
            faces += _segment_box(i + 1, corner, np.zeros(3), link_half_width, albedo)
        faces += _segment_box(
            robot.n_joints, np.zeros(3), robot.tool[:3, 3], link_half_width * 0.9, 0.45
        )
        for m in robot.markers:
            img = cv2.aruco.generateImageMarker(d, m.id, cells)
            self._textures.append(img.astype(np.float32) / 255.0)
            h = m.size * PLATE_SCALE / 2
            faces.append(
                _Face(m.link, m.T_link_marker, h, h, 0.92, len(self._textures) - 1, m.size / 2)
            )
        self.faces = faces

    # ------------------------------------------------------------------ internals
    def _face_poses(self, q) -> list[np.ndarray]:
        L = self.robot.fkine_links(q)
        T_cam_links = self.T_cam_base @ L
        return [T_cam_links[f.link] @ f.T_link_face for f in self.faces]

    def _bbox(self, T: np.ndarray, f: _Face):
        s = np.linspace(-1.0, 1.0, 5)
        edge = np.concatenate(
            [
                np.stack([s, np.ones(5), np.zeros(5)], 1),
                np.stack([s, -np.ones(5), np.zeros(5)], 1),
                np.stack([np.ones(5), s, np.zeros(5)], 1),
                np.stack([-np.ones(5), s, np.zeros(5)], 1),
            ]
        ) * [f.half_w, f.half_h, 0.0]
        P = transform_points(T, edge)
        if np.any(P[:, 2] <= 1.0):
            return None
        xy = P[:, :2] / P[:, 2:]
        r = np.hypot(xy[:, 0], xy[:, 1])
        if r.max() > self.camera.max_valid_radius():
            return None
        uv, _ = cv2.projectPoints(
            P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.camera.K, self.camera.dist
        )
        uv = uv.reshape(-1, 2)
        u0 = int(np.floor(uv[:, 0].min())) - 1
        v0 = int(np.floor(uv[:, 1].min())) - 1
        u1 = int(np.ceil(uv[:, 0].max())) + 2
        v1 = int(np.ceil(uv[:, 1].max())) + 2
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.camera.width), min(v1, self.camera.height)
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def background(self, rng=None) -> np.ndarray:
        """A smooth grey background with a little texture, float32 in [0, 1]."""
        rng = np.random.default_rng(rng)
        h, w = self.camera.shape
        v = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
        base = 0.42 + 0.12 * v + np.zeros((1, w), np.float32)
        tex = rng.normal(0.0, 1.0, (h // 16 + 1, w // 16 + 1)).astype(np.float32)
        tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_CUBIC)
        return np.clip(base + 0.03 * tex, 0.0, 1.0)

    # ------------------------------------------------------------------ public
    def render(
        self,
        q,
        *,
        rng=None,
        noise_sigma: float = 2.0,
        blur_sigma: float = 0.6,
        background: np.ndarray | None = None,
        markers: bool = True,
    ) -> np.ndarray:
        """Render the arm at joint angles ``q`` (radians).

        Parameters
        ----------
        q : (n,) array_like
        rng : None, int or numpy Generator
            Background texture and pixel noise; the same seed gives the same bytes.
        noise_sigma : float
            Gaussian pixel noise, grey levels of 255.
        blur_sigma : float
            Gaussian blur, pixels (0 for none).
        background : (H, W) float array, optional
            Replaces the generated background (values in [0, 1]).
        markers : bool
            False hides the markers and their plates (the bare arm, for the learned baseline).

        Returns
        -------
        image : (H, W) uint8 ndarray
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.n_joints,):
            raise ValueError(f"q must have shape ({self.robot.n_joints},), got {q.shape}")
        rng = np.random.default_rng(rng)
        img = (
            self.background(rng)
            if background is None
            else np.asarray(background, np.float32).copy()
        )
        light = np.array([-0.35, -0.55, -1.0])
        light /= np.linalg.norm(light)
        ss = self.ss
        jobs = []
        for f, T in zip(self.faces, self._face_poses(q), strict=True):
            if f.marker >= 0 and not markers:
                continue
            n, c = T[:3, 2], T[:3, 3]
            if n @ c >= -1e-9:  # back-facing (or edge-on): hidden
                continue
            box = self._bbox(T, f)
            if box is not None:
                jobs.append((f, T, box))
        if not jobs:
            return self._finish(img, rng, noise_sigma, blur_sigma)
        U0 = min(j[2][0] for j in jobs)
        V0 = min(j[2][1] for j in jobs)
        U1 = max(j[2][2] for j in jobs)
        V1 = max(j[2][3] for j in jobs)
        roi = img[V0:V1, U0:U1]
        col = np.repeat(np.repeat(roi, ss, 0), ss, 1)
        depth = np.full(col.shape, np.inf, np.float32)
        offs = (np.arange(ss, dtype=np.float32) + 0.5) / ss - 0.5
        for f, T, (u0, v0, u1, v1) in jobs:
            us = (np.arange(u0, u1, dtype=np.float32)[:, None] + offs).ravel()
            vs = (np.arange(v0, v1, dtype=np.float32)[:, None] + offs).ravel()
            mu, mv = np.meshgrid(us, vs)
            xy = cv2.remap(self._map, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            R, c = T[:3, :3], T[:3, 3]
            n = R[:, 2]
            denom = n[0] * xy[..., 0] + n[1] * xy[..., 1] + n[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (n @ c) / denom
            # local coordinates on the face: R^T (t d - c)
            px, py, pz = t * xy[..., 0] - c[0], t * xy[..., 1] - c[1], t - c[2]
            lu = R[0, 0] * px + R[1, 0] * py + R[2, 0] * pz
            lv = R[0, 1] * px + R[1, 1] * py + R[2, 1] * pz
            inside = (t > 0) & (np.abs(lu) <= f.half_w) & (np.abs(lv) <= f.half_h)
            sl = np.s_[(v0 - V0) * ss : (v1 - V0) * ss, (u0 - U0) * ss : (u1 - U0) * ss]
            dbuf, cbuf = depth[sl], col[sl]
            hit = inside & (t < dbuf)
            if not hit.any():
                continue
            shade = max(0.0, float(-n @ light))
            if f.marker < 0:
                value = np.float32(f.albedo * (0.3 + 0.7 * shade))
            else:
                value = np.full(t.shape, f.albedo, np.float32)
                s = f.marker_half
                in_m = (np.abs(lu) < s) & (np.abs(lv) < s)
                k = self._cells
                ci = np.clip(((lu + s) / (2 * s) * k).astype(np.int64), 0, k - 1)
                ri = np.clip(((s - lv) / (2 * s) * k).astype(np.int64), 0, k - 1)
                bits = self._textures[f.marker][ri, ci]
                value = np.where(in_m, 0.08 + (f.albedo - 0.08) * bits, value)
                value = value * np.float32(0.6 + 0.4 * shade)
            cbuf[hit] = value[hit] if np.ndim(value) else value
            dbuf[hit] = t[hit]
        h, w = V1 - V0, U1 - U0
        img[V0:V1, U0:U1] = col.reshape(h, ss, w, ss).mean(axis=(1, 3))
        return self._finish(img, rng, noise_sigma, blur_sigma)

    def _finish(self, img, rng, noise_sigma, blur_sigma) -> np.ndarray:
        img = img * np.float32(255.0)
        if blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma))
        if noise_sigma > 0:
            img = img + rng.normal(0.0, float(noise_sigma), img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)
