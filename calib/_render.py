"""An exact renderer of a calibration board seen through a known distorted camera.

For every sub-pixel sample the distorted pixel is mapped back to its ray through the inverse of
OpenCV's distortion (``undistortPoints`` iterated to convergence, checked by re-distorting;
samples where the lens model folds back are left as background), the ray is intersected with
the board plane, and the board's pattern is looked up at the hit point: exact square parity for
a chessboard, the ``CharucoBoard.generateImage`` texture for ChArUco. Samples are averaged
(anti-aliasing by supersampling, a box pixel footprint), blurred by a Gaussian point spread and
Gaussian sensor noise is added. Corners of such images sit where
:func:`poseflex_classic.camera.project_points` puts them, up to detector bias, so calibrating on
them must give back the camera.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from poseflex_classic.camera import Camera

from ._board import Board

__all__ = [
    "PLACEABLE",
    "board_inside",
    "board_pose_towards",
    "placeable_board_poses",
    "projection_difference",
    "random_board_poses",
    "render_board_view",
]

_BLACK, _WHITE, _BACKGROUND = 30.0, 225.0, 110.0


@lru_cache(maxsize=4)
def _rays(key: tuple, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised rays ``(H*S, W*S, 2)`` of the sub-pixel samples, and their validity mask."""
    import cv2

    K = np.array(key[0]).reshape(3, 3)
    dist = np.array(key[1])
    w, h = key[2], key[3]
    s = int(supersample)
    off = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(w)[:, None] + off[None, :]).ravel()
    vs = (np.arange(h)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, None, None, None, crit).reshape(-1, 2)
    back, _ = cv2.projectPoints(
        np.hstack([xy, np.ones((xy.shape[0], 1))]).reshape(-1, 1, 3),
        np.zeros(3),
        np.zeros(3),
        K,
        dist,
    )
    cam = Camera(K, dist, w, h)
    r_max = cam.max_valid_radius()
    ok = (np.linalg.norm(back.reshape(-1, 2) - uv, axis=1) < 1e-3) & (np.linalg.norm(xy, axis=1) < r_max)
    return xy.reshape(h * s, w * s, 2), ok.reshape(h * s, w * s)


def _camera_key(camera: Camera) -> tuple:
    return (tuple(camera.K.ravel()), tuple(camera.dist), camera.width, camera.height)


def render_board_view(
    camera: Camera,
    board: Board,
    T_cam_board,
    *,
    supersample: int = 3,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.7,
    margin_squares: float = 1.0,
    rng=None,
) -> np.ndarray:
    """Render the board as an 8-bit gray image seen by ``camera``.

    Parameters
    ----------
    camera : Camera
    board : Board
    T_cam_board : (4, 4) array_like
        Maps board points (mm, z = 0 on the board) into the camera frame.
    supersample : int
        Samples per pixel along each axis (anti-aliasing).
    noise_sigma : float
        Standard deviation of the Gaussian sensor noise, gray levels.
    blur_sigma : float
        Gaussian optical blur (point spread) in pixels, applied after the pixel box filter. Real
        lenses blur; without it gradient-based corner refinement shows "pixel locking", a bias
        of about 0.1 px that depends on the corner's sub-pixel phase.
    margin_squares : float
        White paper around the squared area, in squares.
    rng : None, int or numpy.random.Generator

    Returns
    -------
    image : (H, W) uint8 ndarray

    Examples
    --------
    >>> from calib import parse_board
    >>> cam = Camera.from_focal(80.0, 64, 48)
    >>> T = np.eye(4); T[:3, 3] = [-15.0, -10.0, 100.0]
    >>> render_board_view(cam, parse_board("chessboard:4x3:10"), T, rng=0).shape
    (48, 64)
    """
    from poseflex_classic.camera import as_transform

    T = as_transform(T_cam_board, "T_cam_board")
    if int(supersample) < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if noise_sigma < 0:
        raise ValueError(f"noise_sigma must be >= 0, got {noise_sigma}")
    if blur_sigma < 0:
        raise ValueError(f"blur_sigma must be >= 0, got {blur_sigma}")
    rng = np.random.default_rng(rng)
    s = int(supersample)
    xy, valid = _rays(_camera_key(camera), s)
    R, t = T[:3, :3], T[:3, 3]
    n = R[:, 2]
    d = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = float(n @ t) / denom
    hit = valid & np.isfinite(lam) & (lam > 0)
    p = d * lam[..., None] - t
    q = p @ R  # board coordinates: R^T (p_cam - t)
    qx, qy = q[..., 0], q[..., 1]
    sq = board.square_mm
    value = np.full(qx.shape, _BACKGROUND)
    if board.kind == "chessboard":
        # Squares run from -1 to cols (inner corners at 0..cols-1 squares).
        x0, y0 = -sq, -sq
    else:
        x0, y0 = 0.0, 0.0
    nx, ny = board.squares
    gx, gy = (qx - x0) / sq, (qy - y0) / sq
    m = margin_squares
    paper = hit & (gx >= -m) & (gx < nx + m) & (gy >= -m) & (gy < ny + m)
    inside = hit & (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)
    value[paper] = _WHITE
    if board.kind == "chessboard":
        parity = (np.floor(gx) + np.floor(gy)) % 2 == 0
        value[inside & parity] = _BLACK
    else:
        from ._print import board_image

        ppm = 8.0 / sq * 4  # 32 texture pixels per square
        tex = board_image(board, px_per_mm=ppm).astype(float) / 255.0
        ti = np.clip((gy[inside] * sq * ppm).astype(int), 0, tex.shape[0] - 1)
        tj = np.clip((gx[inside] * sq * ppm).astype(int), 0, tex.shape[1] - 1)
        value[inside] = _BLACK + (_WHITE - _BLACK) * tex[ti, tj]
    h, w = camera.height, camera.width
    img = value.reshape(h, s, w, s).mean(axis=(1, 3))
    if blur_sigma > 0:
        import cv2

        img = cv2.GaussianBlur(img, (0, 0), float(blur_sigma), borderType=cv2.BORDER_REPLICATE)
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    import cv2

    Rx = cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0]
    Ry = cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0]
    Rz = cv2.Rodrigues(np.array([0.0, 0.0, az]))[0]
    return Rz @ Ry @ Rx


def random_board_poses(
    camera: Camera,
    board: Board,
    n: int,
    *,
    tilt: float = 0.6,
    fill: float = 0.55,
    margin_px: float = 6.0,
    spread: float = 0.5,
    rng=None,
) -> list[np.ndarray]:
    """``n`` random board poses ``T_cam_board`` with the whole board inside the image.

    The board centre is aimed at a random pixel, its width covers about ``fill`` of the image
    width, and it is tilted by up to ``tilt`` radians about x and y. The aimed pixels fill the
    central ``spread`` of the image per axis; poses that leave the image are redrawn.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(rng)
    out: list[np.ndarray] = []
    for _ in range(200 * int(n)):
        if len(out) == n:
            break
        u = rng.uniform(0.5 - spread / 2, 0.5 + spread / 2) * camera.width
        v = rng.uniform(0.5 - spread / 2, 0.5 + spread / 2) * camera.height
        f = rng.uniform(0.8, 1.2) * fill
        angles = (rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.3, 0.3))
        T = board_pose_towards(camera, board, (u, v), fill=f, angles=angles)
        if board_inside(camera, board, T, margin_px=margin_px):
            out.append(T)
    if len(out) < n:
        raise ValueError(f"could only place {len(out)} of {n} boards inside the image")
    return out


# The board poses a user can hold up to the camera and the detector still finds: the board's
# width 0.2-0.7 of the image width (seen face on), tilted up to 0.6 rad (34 deg) about the
# camera's x and y axes each, turned up to 0.3 rad about the optical axis, its centre anywhere
# in the image and the whole board inside it. The next-view search looks in this space, and the
# random views it is compared with are drawn from it.
PLACEABLE = dict(fill=(0.2, 0.7), tilt=0.6, spin=0.3)


def placeable_board_poses(
    camera: Camera, board: Board, n: int, *, margin_px: float = 6.0, rng=None
) -> list[np.ndarray]:
    """``n`` board poses drawn uniformly from :data:`PLACEABLE`, the whole board inside the image.

    The aimed pixel is uniform over the image, the fill uniform over ``PLACEABLE['fill']``, the
    tilts and the spin uniform within their limits; poses that leave the image are redrawn.
    """
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(rng)
    f0, f1 = PLACEABLE["fill"]
    tilt, spin = PLACEABLE["tilt"], PLACEABLE["spin"]
    r_valid = camera.max_valid_radius()
    out: list[np.ndarray] = []
    for _ in range(500 * int(n)):
        if len(out) == n:
            break
        uv = rng.uniform(0.0, 1.0, 2) * [camera.width - 1, camera.height - 1]
        angles = (rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-spin, spin))
        T = board_pose_towards(camera, board, uv, fill=rng.uniform(f0, f1), angles=angles)
        if board_inside(camera, board, T, margin_px=margin_px, r_valid=r_valid):
            out.append(T)
    if len(out) < n:
        raise ValueError(f"could only place {len(out)} of {n} boards inside the image")
    return out


def _squares_outline(board: Board) -> np.ndarray:
    """The outer edge of the squared area ``(4, 3)``, mm in the board frame (TL, TR, BR, BL)."""
    bw, bh = board.size_mm
    x0 = -board.square_mm if board.kind == "chessboard" else 0.0
    return np.array([[x0, x0, 0], [x0 + bw, x0, 0], [x0 + bw, x0 + bh, 0], [x0, x0 + bh, 0]], float)


def _board_centre(board: Board) -> np.ndarray:
    return _squares_outline(board).mean(axis=0)


def board_pose_towards(
    camera: Camera,
    board: Board,
    centre_px,
    *,
    fill: float,
    angles=(0.0, 0.0, 0.0),
    ray_xy=None,
) -> np.ndarray:
    """The pose ``T_cam_board`` that puts the board's centre on the ray through ``centre_px``.

    The board is as far away as makes its width ``fill`` of the image width when seen face on,
    and turned by ``angles = (about x, about y, about z)`` radians (``R = Rz Ry Rx``).
    ``ray_xy``, the normalised ray of ``centre_px`` when already known, saves its undistortion.
    """
    from poseflex_classic.camera import undistort_points

    if ray_xy is None:
        u, v = (float(c) for c in centre_px)
        ray_xy = undistort_points(camera, [[u, v]])[0]
    ray = np.append(np.asarray(ray_xy, float), 1.0)
    z = camera.fx * board.size_mm[0] / (float(fill) * camera.width)
    R = _rot(*angles)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = ray * z - R @ _board_centre(board)
    return T


def board_inside(camera: Camera, board: Board, T_cam_board, *, margin_px: float = 6.0, r_valid=None) -> bool:
    """Whether the whole squared area is in front of ``camera`` and inside its image.

    ``r_valid``: the camera's :meth:`~poseflex_classic.camera.Camera.max_valid_radius`, when
    already known.
    """
    from poseflex_classic.camera import project_points

    outline = _squares_outline(board)
    T = np.asarray(T_cam_board, float)
    pc = outline @ T[:3, :3].T + T[:3, 3]
    if np.any(pc[:, 2] <= 0):
        return False
    r_valid = camera.max_valid_radius() if r_valid is None else float(r_valid)
    if np.any(np.linalg.norm(pc[:, :2] / pc[:, 2:], axis=1) > r_valid):
        return False
    uv = project_points(camera, pc)
    return bool(
        np.all(np.isfinite(uv))
        and uv[:, 0].min() > margin_px
        and uv[:, 1].min() > margin_px
        and uv[:, 0].max() < camera.width - 1 - margin_px
        and uv[:, 1].max() < camera.height - 1 - margin_px
    )


def projection_difference(
    camera_a: Camera,
    camera_b: Camera,
    *,
    central: float = 0.9,
    n: int = 41,
    fit_rotation: bool = True,
) -> np.ndarray:
    """Pixel distance between two lens models over the central part of the image.

    Pixels on an ``n x n`` grid over the central ``central`` fraction of the image (per axis) are
    unprojected with ``camera_a`` and projected with ``camera_b``. With ``fit_rotation`` the rays
    are first turned by the rotation that best aligns the two models (as mrcal's
    ``projection_diff`` does): a calibration fixes the camera frame only through the board poses,
    and a small rotation of it trades off against the principal point.

    Returns
    -------
    diff_px : (n * n,) ndarray
    """
    from poseflex_classic.camera import project_points, undistort_points

    if not 0 < central <= 1:
        raise ValueError(f"central must be in (0, 1], got {central}")
    w, h = camera_a.width, camera_a.height
    mx, my = (1 - central) / 2 * (w - 1), (1 - central) / 2 * (h - 1)
    uu, vv = np.meshgrid(np.linspace(mx, w - 1 - mx, n), np.linspace(my, h - 1 - my, n))
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    xy = undistort_points(camera_a, uv)
    p = np.hstack([xy, np.ones((xy.shape[0], 1))])
    if not fit_rotation:
        return np.linalg.norm(project_points(camera_b, p) - uv, axis=1)
    import cv2
    from scipy.optimize import least_squares

    def resid(rvec):
        R = cv2.Rodrigues(rvec)[0]
        return (project_points(camera_b, p @ R.T) - uv).ravel()

    sol = least_squares(resid, np.zeros(3), x_scale=1e-3)
    return np.linalg.norm(resid(sol.x).reshape(-1, 2), axis=1)
