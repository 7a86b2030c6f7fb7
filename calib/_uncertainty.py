"""How far to trust a calibration: projection uncertainty over the image, and the next view.

The calibration is a least-squares problem in the intrinsics ``theta`` (the freed ones of fx,
fy, cx, cy, k1..k6) and one pose ``(rvec, tvec)`` per view. Its Jacobian ``J`` (OpenCV's
``projectPoints`` derivatives at the solution) gives the normal matrix ``J^T J``, whose
intrinsics block, after the poses are eliminated by the Schur complement

    S = sum_i  A_i - B_i C_i^-1 B_i^T,   A_i = Ji^T Ji,  B_i = Ji^T Ei,  C_i = Ei^T Ei

(``Ji``, ``Ei`` the view's intrinsics and pose columns), is the information about ``theta``
with the poses unknown. ``Cov(theta) = s^2 S^-1`` with ``s`` the measured corner noise
(``sqrt(RSS / (2N - dof))``): the full covariance, not only OpenCV's diagonal
``stdDeviationsIntrinsics``.

A fixed ray of the camera frame projects to ``q(theta)``; its covariance ``G Cov G^T`` (``G``
the 2 x P derivative of the projection) is the spread of the pixel a given ray lands on. The
camera frame is held fixed: no rotation is fitted between the estimate and the truth (mrcal's
figure lets the frame move with the boards, and so reports less than a user sees when the
camera's pose in the world is fixed by other means). ``sigma_px`` is the largest one-sigma
displacement in any direction, the square root of the largest eigenvalue of that 2 x 2
covariance.

A new view adds its own Schur term to ``S`` (views' poses are independent), so the sigma
after a candidate view is predicted exactly in the linear model without solving again;
:func:`suggest_next_view` scores a grid of board poses that way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from poseflex_classic.camera import Camera

from ._board import Board

__all__ = [
    "IntrinsicsCovariance",
    "UncertainRegion",
    "UncertaintyMap",
    "ViewSuggestion",
    "corner_cell_gaps",
    "free_intrinsics",
    "intrinsics_covariance",
    "predicted_max_sigma",
    "projection_covariance",
    "projection_uncertainty",
    "suggest_next_view",
    "uncertain_region",
    "write_uncertainty_csv",
]

FULL_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def free_intrinsics(flags: int, n_dist: int, aspect: float = 1.0) -> tuple[tuple[str, ...], np.ndarray]:
    """The intrinsics a calibration with OpenCV ``flags`` frees, and their basis.

    Returns
    -------
    names : tuple of str
        ``'f'`` stands for the focal length when the aspect ratio is fixed (``fy = aspect f``).
    E : (4 + n_dist, P) ndarray
        Maps a change of the free parameters to a change of ``(fx, fy, cx, cy, dist...)``.

    Examples
    --------
    >>> names, E = free_intrinsics(0, 5)
    >>> names
    ('fx', 'fy', 'cx', 'cy', 'k1', 'k2', 'p1', 'p2', 'k3')
    >>> free_intrinsics(14464, 5)[0]  # FIX_K3..K6 and zero tangential, as in OpenCV's calib1
    ('fx', 'fy', 'cx', 'cy', 'k1', 'k2', 'p1', 'p2')
    """
    import cv2

    n_dist = int(n_dist)
    n_full = 4 + n_dist
    cols: list[np.ndarray] = []
    names: list[str] = []

    def unit(i: int) -> np.ndarray:
        e = np.zeros(n_full)
        e[i] = 1.0
        return e

    if not flags & cv2.CALIB_FIX_FOCAL_LENGTH:
        if flags & cv2.CALIB_FIX_ASPECT_RATIO:
            e = unit(0)
            e[1] = float(aspect)
            cols.append(e)
            names.append("f")
        else:
            cols += [unit(0), unit(1)]
            names += ["fx", "fy"]
    if not flags & cv2.CALIB_FIX_PRINCIPAL_POINT:
        cols += [unit(2), unit(3)]
        names += ["cx", "cy"]
    fixed = {
        "k1": flags & cv2.CALIB_FIX_K1,
        "k2": flags & cv2.CALIB_FIX_K2,
        "p1": flags & (cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_TANGENT_DIST),
        "p2": flags & (cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_TANGENT_DIST),
        "k3": flags & cv2.CALIB_FIX_K3,
        "k4": flags & cv2.CALIB_FIX_K4 or not flags & cv2.CALIB_RATIONAL_MODEL,
        "k5": flags & cv2.CALIB_FIX_K5 or not flags & cv2.CALIB_RATIONAL_MODEL,
        "k6": flags & cv2.CALIB_FIX_K6 or not flags & cv2.CALIB_RATIONAL_MODEL,
    }
    for j, name in enumerate(FULL_NAMES[4 : 4 + min(n_dist, 8)]):
        if not fixed[name]:
            cols.append(unit(4 + j))
            names.append(name)
    E = np.stack(cols, axis=1) if cols else np.zeros((n_full, 0))
    return tuple(names), E


@dataclass(frozen=True, eq=False)
class IntrinsicsCovariance:
    """The full covariance of the freed intrinsics, the board poses marginalised out.

    Attributes
    ----------
    names : tuple of str
        The freed intrinsics (see :func:`free_intrinsics`).
    basis : (4 + n_dist, P) ndarray
        From free parameters to ``(fx, fy, cx, cy, dist...)``.
    information : (P, P) ndarray
        The Schur complement ``S`` of the normal matrix, for unit corner noise (px^-2).
    noise_px : float
        The corner noise measured from the residuals, per axis, px.
    cov : (P, P) ndarray
        ``noise_px**2 S^-1``.
    n_corners, n_views : int
    rank_deficient : bool
        ``S`` is singular: some combination of intrinsics is not determined (its sigma is inf).
    """

    names: tuple[str, ...]
    basis: np.ndarray
    information: np.ndarray
    noise_px: float
    cov: np.ndarray
    n_corners: int
    n_views: int
    rank_deficient: bool = False

    @property
    def std(self) -> dict:
        """One-sigma standard deviations by name."""
        return {n: float(np.sqrt(max(c, 0.0))) for n, c in zip(self.names, np.diag(self.cov), strict=True)}

    def with_information(self, extra: np.ndarray) -> IntrinsicsCovariance:
        """The covariance after adding ``extra`` information (a new view's Schur term)."""
        S = self.information + extra
        cov, bad = _invert(S, self.noise_px)
        return IntrinsicsCovariance(
            self.names, self.basis, S, self.noise_px, cov, self.n_corners, self.n_views + 1, bad
        )


def _invert(S: np.ndarray, noise_px: float) -> tuple[np.ndarray, bool]:
    """``noise^2 S^-1`` and whether ``S`` is singular (then its null directions get inf)."""
    P = S.shape[0]
    if P == 0:
        return np.zeros((0, 0)), False
    d = np.sqrt(np.clip(np.diag(S), 1e-300, None))
    Sn = S / np.outer(d, d)  # equilibrate: fx in px and k3 differ by ten orders
    w, V = np.linalg.eigh(Sn)
    bad = bool(w.min() <= 1e-12 * w.max())
    winv = np.where(w > 1e-12 * w.max(), 1.0 / np.where(w > 0, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        inv = (V * winv) @ V.T
    if bad:
        inv = np.where(np.isfinite(inv), inv, np.inf)
    return noise_px**2 * inv / np.outer(d, d), bad


def _jacobian(camera: Camera, points, rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
    """Projected pixels ``(N, 2)`` and OpenCV's Jacobian ``(2N, 10 + n_dist)``."""
    import cv2

    uv, jac = cv2.projectPoints(
        np.asarray(points, float).reshape(-1, 1, 3),
        np.asarray(rvec, float).reshape(3),
        np.asarray(tvec, float).reshape(3),
        camera.K,
        camera.dist,
    )
    return uv.reshape(-1, 2), jac


def _view_information(camera: Camera, points, rvec, tvec, basis: np.ndarray) -> np.ndarray:
    """One view's Schur term ``A - B C^-1 B^T`` (unit noise), its pose eliminated."""
    _, jac = _jacobian(camera, points, rvec, tvec)
    Je = jac[:, :6]
    Ji = jac[:, 6 : 10 + camera.dist.size] @ basis
    A = Ji.T @ Ji
    B = Ji.T @ Je
    C = Je.T @ Je
    return A - B @ np.linalg.solve(C, B.T)


def intrinsics_covariance(cal) -> IntrinsicsCovariance:
    """The full covariance of the intrinsics of a :class:`Calibration`, poses marginalised.

    The corner noise is measured from the residuals with the degrees of freedom taken off:
    ``noise^2 = RSS / (2N - P - 6 n_views)``. With ``release_object`` the refined board points
    are used as exact (their own uncertainty is not propagated).
    """
    camera = cal.camera
    names, E = free_intrinsics(cal.flags, camera.dist.size, camera.fy / camera.fx)
    P = len(names)
    S = np.zeros((P, P))
    rss, n = 0.0, 0
    board_points = cal.object_points_mm if cal.object_points_mm is not None else cal.board.object_points()
    for v in cal.views:
        S += _view_information(camera, board_points[v.ids], v.rvec, v.tvec, E)
        rss += float(np.sum(v.residual_px**2))
        n += v.ids.size
    dof = 2 * n - P - 6 * len(cal.views)
    if dof <= 0:
        raise ValueError(f"cal: {2 * n} corner coordinates cannot determine {P + 6 * len(cal.views)} unknowns")
    noise = float(np.sqrt(rss / dof))
    cov, bad = _invert(S, noise)
    return IntrinsicsCovariance(names, E, S, noise, cov, n, len(cal.views), bad)


def _projection_jacobian(camera: Camera, uv_px: np.ndarray, basis: np.ndarray, *, clamp: bool = False) -> np.ndarray:
    """``(N, 2, P)``: how the pixel of the fixed ray behind each ``uv_px`` moves with theta.

    Where the lens model folds back it cannot map the pixel: no ray, rows of inf; with
    ``clamp`` the ray at the edge of the model's valid radius in the pixel's direction stands
    in (the next-view search must still aim at such parts of the image).
    """
    from poseflex_classic.camera import undistort_points

    uv_px = np.asarray(uv_px, float)
    xy = undistort_points(camera, uv_px)
    r_valid = camera.max_valid_radius()
    back, _ = _jacobian(camera, np.hstack([xy, np.ones((xy.shape[0], 1))]), np.zeros(3), np.zeros(3))
    folded = (np.linalg.norm(back - uv_px, axis=1) > 1e-3) | (np.linalg.norm(xy, axis=1) > r_valid)
    if clamp and folded.any():
        d = (uv_px[folded] - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        xy[folded] = 0.98 * r_valid * d
    _, jac = _jacobian(camera, np.hstack([xy, np.ones((xy.shape[0], 1))]), np.zeros(3), np.zeros(3))
    G = (jac[:, 6 : 10 + camera.dist.size] @ basis).reshape(-1, 2, basis.shape[1])
    if not clamp:
        G[folded] = np.inf
    return G


def projection_covariance(camera: Camera, cov: IntrinsicsCovariance, uv_px) -> np.ndarray:
    """The ``(N, 2, 2)`` covariance (px^2) of where the camera-frame ray behind each pixel lands.

    Where the lens model folds back (the pixel is beyond the radius up to which the radial
    distortion is monotonic, or does not round-trip), the pixel has no ray: inf.

    Examples
    --------
    >>> import numpy as np
    >>> cam = Camera.from_focal(100.0, 64, 48, dist=(0, 0, 0, 0, 0))
    >>> names, E = free_intrinsics(0, 5)
    >>> c = IntrinsicsCovariance(names, E, np.eye(9), 1.0, np.diag([1.0, 1, 4, 4, 0, 0, 0, 0, 0]), 0, 0)
    >>> projection_covariance(cam, c, [[31.5, 23.5]]).round(6).tolist()  # at the centre: cx, cy
    [[[4.0, 0.0], [0.0, 4.0]]]
    """
    uv = np.asarray(uv_px, float)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv_px must have shape (N, 2), got {uv.shape}")
    G = _projection_jacobian(camera, uv, cov.basis)
    bad = ~np.all(np.isfinite(G), axis=(1, 2))
    G[bad] = 0.0
    C = np.einsum("nip,pq,njq->nij", G, cov.cov, G, optimize=True)
    C[bad] = np.inf
    return C


def _largest_sigma(C: np.ndarray) -> np.ndarray:
    """sqrt of the largest eigenvalue of each symmetric 2 x 2 in ``(..., 2, 2)``."""
    a, b, c = C[..., 0, 0], C[..., 0, 1], C[..., 1, 1]
    with np.errstate(invalid="ignore"):
        lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return np.sqrt(np.where(np.isnan(lam), np.inf, np.clip(lam, 0, None)))


def image_grid(size: tuple[int, int], grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions of a ``grid = (cols, rows)`` spanning the image, pixel centres 0..w-1."""
    w, h = size
    gx, gy = (int(g) for g in grid)
    if gx < 2 or gy < 2:
        raise ValueError(f"grid must be at least 2x2, got {grid}")
    return np.linspace(0, w - 1, gx), np.linspace(0, h - 1, gy)


@dataclass(frozen=True, eq=False)
class UncertaintyMap:
    """One-sigma projection uncertainty on a regular grid over the image.

    Attributes
    ----------
    x_px : (cols,) ndarray
    y_px : (rows,) ndarray
    sigma_px : (rows, cols) ndarray
        The largest one-sigma displacement in any direction, px.
    cov_px2 : (rows, cols, 2, 2) ndarray
    noise_px : float
        The corner noise the covariance is scaled by.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    sigma_px: np.ndarray
    cov_px2: np.ndarray
    noise_px: float

    @property
    def size(self) -> tuple[int, int]:
        return int(np.rint(self.x_px[-1])) + 1, int(np.rint(self.y_px[-1])) + 1

    @property
    def max_sigma_px(self) -> float:
        return float(np.max(self.sigma_px))

    def rows(self) -> np.ndarray:
        """``(rows * cols, 3)`` of ``x, y, sigma_px``, row by row."""
        xx, yy = np.meshgrid(self.x_px, self.y_px)
        return np.stack([xx.ravel(), yy.ravel(), self.sigma_px.ravel()], axis=1)


def projection_uncertainty(
    cal, *, grid: tuple[int, int] = (40, 30), covariance: IntrinsicsCovariance | None = None
) -> UncertaintyMap:
    """The projection uncertainty of a calibration over the image (camera frame held fixed).

    Parameters
    ----------
    cal : Calibration
    grid : (cols, rows)
        Grid points spanning the image from pixel 0 to w - 1 (and h - 1).
    covariance : IntrinsicsCovariance, optional
        Default :func:`intrinsics_covariance` of ``cal``.

    Returns
    -------
    UncertaintyMap
    """
    cov = covariance if covariance is not None else intrinsics_covariance(cal)
    camera = cal.camera
    xs, ys = image_grid(camera.size, grid)
    xx, yy = np.meshgrid(xs, ys)
    C = projection_covariance(camera, cov, np.stack([xx.ravel(), yy.ravel()], axis=1))
    C = C.reshape(len(ys), len(xs), 2, 2)
    return UncertaintyMap(xs, ys, _largest_sigma(C), C, cov.noise_px)


def write_uncertainty_csv(path, umap: UncertaintyMap):
    """Write ``x,y,sigma_px`` (SPEC section 6), one row per grid point; return the path."""
    from pathlib import Path

    path = Path(path)
    lines = ["x,y,sigma_px"]
    lines += [f"{x:.2f},{y:.2f},{s:.5f}" for x, y, s in umap.rows()]
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------------ regions

_PART_NAMES = (
    ("top-left corner", "top edge", "top-right corner"),
    ("left edge", "centre", "right edge"),
    ("bottom-left corner", "bottom edge", "bottom-right corner"),
)


@dataclass(frozen=True)
class UncertainRegion:
    """Where sigma exceeds a threshold.

    Attributes
    ----------
    threshold_px : float
    fraction : float
        Of the image (grid points).
    central_fraction : float
        Of the central 90 % of the image (per axis), where most work happens.
    parts : tuple of (name, fraction)
        The ninths of the image (``'top-left corner'``, ``'top edge'``, ... ``'centre'``) the
        region reaches, with the share of each above the threshold.
    box_px : (x0, y0, x1, y1)
    max_sigma_px : float
    max_at_px : (x, y)
    """

    threshold_px: float
    fraction: float
    central_fraction: float
    parts: tuple[tuple[str, float], ...]
    box_px: tuple[float, float, float, float]
    max_sigma_px: float
    max_at_px: tuple[float, float]

    def __bool__(self) -> bool:
        return self.fraction > 0

    def describe(self) -> str:
        """One line naming the region."""
        if not self:
            return (
                f"sigma <= {self.threshold_px:.2f} px everywhere (largest {self.max_sigma_px:.3f} px "
                f"at ({self.max_at_px[0]:.0f}, {self.max_at_px[1]:.0f}))"
            )
        if self.fraction == 1.0:
            parts = "the whole image"
        else:
            parts = ", ".join(f"{n} {100 * f:.0f} %" for n, f in self.parts)
        x0, y0, x1, y1 = self.box_px
        return (
            f"sigma > {self.threshold_px:.2f} px over {100 * self.fraction:.0f} % of the image "
            f"({100 * self.central_fraction:.0f} % of its central 90 %): {parts}; within "
            f"x {x0:.0f}..{x1:.0f}, y {y0:.0f}..{y1:.0f} px; largest {self.max_sigma_px:.2f} px "
            f"at ({self.max_at_px[0]:.0f}, {self.max_at_px[1]:.0f})"
        )


def uncertain_region(umap: UncertaintyMap, threshold_px: float = 0.5) -> UncertainRegion:
    """The part of the image where the one-sigma projection uncertainty exceeds ``threshold_px``.

    Examples
    --------
    >>> import numpy as np
    >>> s = np.zeros((3, 3)); s[0, 0] = 1.0
    >>> m = UncertaintyMap(np.array([0.0, 50, 99]), np.array([0.0, 25, 49]), s, None, 0.1)
    >>> r = uncertain_region(m, 0.5)
    >>> r.parts, round(r.fraction, 3)
    ((('top-left corner', 1.0),), 0.111)
    """
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be > 0, got {threshold_px}")
    s = umap.sigma_px
    over = s > threshold_px
    w, h = umap.size
    xx, yy = np.meshgrid(umap.x_px, umap.y_px)
    mx, my = 0.05 * (w - 1), 0.05 * (h - 1)
    central = (xx >= mx) & (xx <= w - 1 - mx) & (yy >= my) & (yy <= h - 1 - my)
    col = np.clip((xx / w * 3).astype(int), 0, 2)
    row = np.clip((yy / h * 3).astype(int), 0, 2)
    parts = []
    for r in range(3):
        for c in range(3):
            cell = (row == r) & (col == c)
            f = float(np.mean(over[cell])) if np.any(cell) else 0.0
            if f > 0:
                parts.append((_PART_NAMES[r][c], f))
    i = np.unravel_index(int(np.argmax(s)), s.shape)
    if over.any():
        box = (float(xx[over].min()), float(yy[over].min()), float(xx[over].max()), float(yy[over].max()))
    else:
        box = (0.0, 0.0, 0.0, 0.0)
    return UncertainRegion(
        float(threshold_px),
        float(np.mean(over)),
        float(np.mean(over[central])) if central.any() else 0.0,
        tuple(parts),
        box,
        float(s[i]),
        (float(xx[i]), float(yy[i])),
    )


def corner_cell_gaps(cal, grid: tuple[int, int] = (8, 6)) -> list[str]:
    """The image corners (corner cells of ``grid``) that hold no detected board corner."""
    from ._report import grid_coverage

    uv = np.concatenate([v.uv_px for v in cal.views])
    counts = grid_coverage(uv, cal.camera.size, grid)
    names = {(0, 0): "top-left", (0, -1): "top-right", (-1, 0): "bottom-left", (-1, -1): "bottom-right"}
    return [n for (r, c), n in names.items() if counts[r, c] == 0]


# ------------------------------------------------------------------------ the next view


@dataclass(frozen=True, eq=False)
class ViewSuggestion:
    """The board pose that lowers the largest sigma over the image the most.

    Attributes
    ----------
    T_cam_board : (4, 4) ndarray
    centre_px : (2,) ndarray
        Where the board's centre appears.
    distance_mm : float
        Camera to board centre.
    fill : float
        The board's width over the image width, face on at that distance.
    tilt_x, tilt_y : float
        Rotation of the board about the camera's x and y axes, radians.
    outline_px : (4, 2) ndarray
        The board's outer corners in the image.
    max_sigma_px : float
        Now.
    predicted_max_sigma_px : float
        After adding the view, at the current corner noise (linear prediction).
    n_candidates : int
        Board poses scored.
    image_size : (width, height)
    spin : float
        Rotation about the optical axis, radians.
    """

    T_cam_board: np.ndarray
    centre_px: np.ndarray
    distance_mm: float
    fill: float
    tilt_x: float
    tilt_y: float
    outline_px: np.ndarray
    max_sigma_px: float
    predicted_max_sigma_px: float
    n_candidates: int
    image_size: tuple[int, int]
    spin: float = 0.0

    def describe(self) -> str:
        w, h = self.image_size
        u, v = self.centre_px
        w_part = _PART_NAMES[min(2, max(0, int(v / h * 3)))][min(2, max(0, int(u / w * 3)))]
        return (
            f"board centre at ({self.centre_px[0]:.0f}, {self.centre_px[1]:.0f}) px ({w_part}), "
            f"{self.distance_mm:.0f} mm away (about {100 * self.fill:.0f} % of the image width), "
            f"tilted {np.degrees(self.tilt_x):+.0f} deg about x and "
            f"{np.degrees(self.tilt_y):+.0f} deg about y, turned {np.degrees(self.spin):+.0f} deg about the "
            f"optical axis: largest sigma {self.max_sigma_px:.3f} "
            f"-> {self.predicted_max_sigma_px:.3f} px (predicted, {self.n_candidates} poses scored)"
        )


def _max_sigma(G: np.ndarray, cov: np.ndarray) -> float:
    """The largest sigma over the rows of ``G`` where the lens model maps (finite rows)."""
    if not np.all(np.isfinite(cov)):
        return float("inf")
    G = G[np.all(np.isfinite(G), axis=(1, 2))]
    gu, gv = G[:, 0, :], G[:, 1, :]
    cu, cv = gu @ cov, gv @ cov
    C = np.empty((G.shape[0], 2, 2))
    C[:, 0, 0] = np.sum(cu * gu, axis=1)
    C[:, 0, 1] = C[:, 1, 0] = np.sum(cu * gv, axis=1)
    C[:, 1, 1] = np.sum(cv * gv, axis=1)
    return float(np.max(_largest_sigma(C)))


def _information_batch(camera: Camera, points: np.ndarray, poses, basis: np.ndarray) -> np.ndarray:
    """``(M, P, P)``: the Schur term of each board pose in ``poses`` (unit noise)."""
    import cv2

    n_int = 10 + camera.dist.size
    Ji, Je = [], []
    for T in poses:
        T = np.asarray(T, float)
        _, jac = _jacobian(camera, points, cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3])
        Je.append(jac[:, :6])
        Ji.append(jac[:, 6:n_int] @ basis)
    Ji, Je = np.asarray(Ji), np.asarray(Je)
    A = np.einsum("mkp,mkq->mpq", Ji, Ji)
    B = np.einsum("mkp,mkq->mpq", Ji, Je)
    C = np.einsum("mkp,mkq->mpq", Je, Je)
    return A - B @ np.linalg.solve(C, np.swapaxes(B, 1, 2))


def _max_sigma_batch(G: np.ndarray, S: np.ndarray, noise_px: float, chunk: int = 256) -> np.ndarray:
    """The largest sigma over the finite rows of ``G`` for each information matrix in ``S``.

    ``(M,)``; inf where ``S`` is singular. The covariance is ``noise^2 S^-1`` as in
    :func:`_invert`, factored as ``L L^T`` so that ``G L`` gives the 2 x 2 covariances.
    """
    G = np.where(np.all(np.isfinite(G), axis=(1, 2))[:, None, None], G, 0.0)
    out = np.empty(S.shape[0])
    for a in range(0, S.shape[0], chunk):
        Sc = S[a : a + chunk]
        d = np.sqrt(np.clip(np.einsum("mii->mi", Sc), 1e-300, None))
        w, V = np.linalg.eigh(Sc / (d[:, :, None] * d[:, None, :]))
        bad = w.min(axis=1) <= 1e-12 * w.max(axis=1)
        L = noise_px * V / np.sqrt(np.clip(w, 1e-300, None))[:, None, :] / d[:, :, None]
        H = np.matmul(G[None], L[:, None])  # (m, N, 2, P)
        C = np.empty((*H.shape[:2], 2, 2))
        C[..., 0, 0] = np.sum(H[:, :, 0] ** 2, axis=-1)
        C[..., 0, 1] = C[..., 1, 0] = np.sum(H[:, :, 0] * H[:, :, 1], axis=-1)
        C[..., 1, 1] = np.sum(H[:, :, 1] ** 2, axis=-1)
        out[a : a + chunk] = np.where(bad, np.inf, _largest_sigma(C).max(axis=1))
    return out


def predicted_max_sigma(
    cal,
    poses,
    *,
    grid: tuple[int, int] = (40, 30),
    covariance: IntrinsicsCovariance | None = None,
) -> np.ndarray:
    """The largest sigma over the image after adding each board pose on its own.

    Parameters
    ----------
    cal : Calibration
    poses : sequence of (4, 4) array_like
        Candidate ``T_cam_board``; every board corner is taken as seen.

    Returns
    -------
    max_sigma_px : (len(poses),) ndarray
    """
    cov = covariance if covariance is not None else intrinsics_covariance(cal)
    camera = cal.camera
    xs, ys = image_grid(camera.size, grid)
    xx, yy = np.meshgrid(xs, ys)
    G = _projection_jacobian(camera, np.stack([xx.ravel(), yy.ravel()], axis=1), cov.basis, clamp=True)
    if len(poses) == 0:
        return np.zeros(0)
    X = _information_batch(camera, cal.board.object_points(), poses, cov.basis)
    return _max_sigma_batch(G, cov.information[None] + X, cov.noise_px)


def _candidate_poses(camera: Camera, board: Board, fills, tilts, positions) -> tuple[list, np.ndarray]:
    """Board poses on a grid of aim pixel x fill x tilt about x x tilt about y (no spin).

    The poses of :func:`calib._render.board_pose_towards`, built all at once; those that keep
    the squared area inside the image by 4 px (as :func:`calib._render.board_inside`) are
    returned with their parameters ``(u, v, log fill, tx, ty, spin)``.
    """
    import cv2

    from poseflex_classic.camera import undistort_points

    from ._render import _board_centre, _rot, _squares_outline

    gx, gy = positions
    uu, vv = np.meshgrid(
        np.linspace(0.04, 0.96, gx) * (camera.width - 1),
        np.linspace(0.04, 0.96, gy) * (camera.height - 1),
    )
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    rays = np.hstack([undistort_points(camera, uv), np.ones((uv.shape[0], 1))])
    centre, outline = _board_centre(board), _squares_outline(board)
    angles = [(tx, ty) for tx in tilts for ty in tilts]
    Rs = np.array([_rot(tx, ty, 0.0) for tx, ty in angles])  # (A, 3, 3)
    zs = camera.fx * board.size_mm[0] / (np.asarray(fills, float) * camera.width)  # (F,)
    # t[f, a, p] = ray_p z_f - R_a centre; outline points R_a o + t
    t = rays[None, None] * zs[:, None, None, None] - (Rs @ centre)[None, :, None, :]
    pc = np.einsum("aij,kj->aki", Rs, outline)[None, :, None] + t[:, :, :, None, :]  # (F, A, P, 4, 3)
    pts = pc.reshape(-1, 3)
    front = pts[:, 2] > 0
    z = np.where(front, pts[:, 2], 1.0)
    in_radius = np.linalg.norm(pts[:, :2] / z[:, None], axis=1) <= camera.max_valid_radius()
    proj, _ = cv2.projectPoints(
        np.where(front[:, None], pts, 1.0).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist
    )
    q = proj.reshape(-1, 2)
    m = 4.0
    ok = (
        front
        & in_radius
        & np.all(np.isfinite(q), axis=1)
        & (q[:, 0] > m)
        & (q[:, 1] > m)
        & (q[:, 0] < camera.width - 1 - m)
        & (q[:, 1] < camera.height - 1 - m)
    )
    ok = ok.reshape(len(zs), len(angles), uv.shape[0], 4).all(axis=3)
    poses, params = [], []
    for f, a, k in zip(*np.nonzero(ok), strict=True):
        T = np.eye(4)
        T[:3, :3] = Rs[a]
        T[:3, 3] = t[f, a, k]
        poses.append(T)
        params.append((uv[k, 0], uv[k, 1], np.log(fills[f]), angles[a][0], angles[a][1], 0.0))
    return poses, np.array(params, float).reshape(-1, 6)


def _folds_inside(camera: Camera) -> bool:
    """Whether the lens model folds back inside the image: some pixel has no ray.

    The radial polynomial reaches its largest distorted radius at ``Camera.max_valid_radius``;
    if that falls short of the image corners (in the model's normalised coordinates), the model
    maps no ray onto the outer part of the image, which no real lens does.
    """
    k = np.zeros(8)
    k[: min(8, camera.dist.size)] = camera.dist[:8]
    r = camera.max_valid_radius()
    r2 = r * r
    rd = r * (1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3) / (1 + k[5] * r2 + k[6] * r2**2 + k[7] * r2**3)
    w, h = camera.size
    du = max(camera.cx, w - 1 - camera.cx) / camera.fx
    dv = max(camera.cy, h - 1 - camera.cy) / camera.fy
    return bool(rd < np.hypot(du, dv))


def _planning_calibration(cal, cov: IntrinsicsCovariance, k3_sigma: float = 2.0):
    """The calibration the next-view search plans with, and whether it is not ``cal`` itself.

    A poor start (boards only in the middle, strong distortion) leaves k3 undetermined, and its
    estimate often bends the lens wildly outside the corners the boards covered: it folds back
    inside the image (the model draws no ray onto the outer image, so a board cannot be aimed
    there and the sigma there is undefined), or its sigma runs to 1e6 px. The linear prediction
    at such a lens means little: "after" was predicted 1-1.5 px where solving again gave 3-30.
    When the lens folds inside the image, or ``|k3|`` is under ``k3_sigma`` of its sigma, the
    search plans with the same views solved again with fewer radial terms (k3 fixed at 0, then
    k2 too), the first fit that does not fold inside the image. The information is still that of
    ``cal``'s model (its flags, k3 free), taken at this tamer lens and its board poses.
    """
    import dataclasses

    import cv2

    from ._solve import _residuals, _rms, _solve

    weak = False
    if "k3" in cov.names:
        i = cov.names.index("k3")
        weak = bool(abs(cal.camera.dist[4]) < k3_sigma * np.sqrt(max(cov.cov[i, i], 0.0)))
    if cal.release_object or not (weak or _folds_inside(cal.camera)):
        return cal, False
    obj = cal.board.object_points()
    objs = [obj[v.ids] for v in cal.views]
    imgs = [v.uv_px for v in cal.views]
    fix = cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6
    for extra in (fix, fix | cv2.CALIB_FIX_K2):
        flags = (cal.flags & ~cv2.CALIB_RATIONAL_MODEL) | extra
        try:
            _, K, dist, rvecs, tvecs, _, _ = _solve(objs, imgs, cal.camera.size, flags)
        except cv2.error:
            continue
        d = np.zeros(cal.camera.dist.size)
        d[: min(5, d.size)] = dist[: min(5, d.size)]
        camera = Camera(K, d, *cal.camera.size, cal.camera.name)
        if _folds_inside(camera):
            continue
        views = tuple(
            dataclasses.replace(
                v, rvec=rv, tvec=tv, residual_px=(res := _residuals(o, v.uv_px, K, d, rv, tv)), rms_px=_rms(res)
            )
            for v, o, rv, tv in zip(cal.views, objs, rvecs, tvecs, strict=True)
        )
        return dataclasses.replace(cal, camera=camera, views=views, covariance=None), True
    return cal, False


def suggest_next_view(
    cal,
    *,
    grid: tuple[int, int] = (40, 30),
    fills=(0.2, 0.3, 0.42, 0.56, 0.7),
    tilts=(-0.6, -0.3, 0.0, 0.3, 0.6),
    positions: tuple[int, int] = (9, 7),
    refine: int = 4,
    margin_sigma: float = 1.0,
    search_grid: tuple[int, int] = (20, 15),
    overscan: float = 0.05,
    covariance: IntrinsicsCovariance | None = None,
    plan_lens: bool = True,
    k3_sigma: float = 2.0,
) -> ViewSuggestion | None:
    """From the current views, the board pose that would lower the largest sigma the most.

    The search is over the board poses a user can place (:data:`calib._render.PLACEABLE`: fill,
    tilts about x and y, spin about the optical axis, within limits, the whole board inside the
    image). A candidate must keep the board inside the image even where the current lens is off
    by ``margin_sigma`` sigma at the board's outline: a chessboard that leaves the image is not
    detected. Its outline must also stay within the radius up to which the current lens model
    does not fold back (``Camera.max_valid_radius``): beyond it the model draws the board inside
    the image where it is outside (a poor start's estimate can fold inside the image).

    0. With ``plan_lens``, where the lens folds back inside the image or ``|k3|`` is under
       ``k3_sigma`` of its sigma, the search plans with the views solved again without k3 (and
       without k2 if that still folds; see :func:`_planning_calibration`): its geometry and the
       linear prediction are taken there, ``max_sigma_px`` (now) is still ``cal``'s. Chosen on
       seeds 3000-3039 of the benchmark's next-view trials: 96/120 -> 101/120 wins for the fold
       rule alone, 104/120 with the k3 rule too.
    1. Candidates: the board's centre aimed at each of ``positions = (cols, rows)`` pixels spread
       over the image, at each ``fill`` (board width over image width, which sets the distance),
       tilted about x and y by each pair of ``tilts`` (radians). Each is scored by the largest
       sigma after adding it (its Schur term added to the information, as
       :func:`predicted_max_sigma`), on the coarser ``search_grid``, which spans the image widened
       by ``overscan`` of its size on each side: the largest sigma sits in the image corners,
       whose rays move when the lens is solved again with the new view (the 5 % and the 1-sigma
       margin were chosen on strong-distortion trials, seeds 3000-3011 of the benchmark, and
       checked again on seeds 3000-3039: 0 %, 10 % overscan and a 0.5 or 2-sigma margin did no
       better).
    2. The best ``refine`` candidates with different aim pixels are polished by Nelder-Mead
       (scipy, bounded to the placeable space) over the continuous pose: aim pixel, fill, the two
       tilts and the spin.
    3. The winner is scored again on ``grid``.

    Returns
    -------
    ViewSuggestion, or None when no candidate fits inside the image.
    """
    import dataclasses

    from scipy.optimize import minimize

    from poseflex_classic.camera import project_points

    from ._render import PLACEABLE, _board_centre, _squares_outline, board_pose_towards

    cov = covariance if covariance is not None else intrinsics_covariance(cal)
    xs, ys = image_grid(cal.camera.size, grid)
    xx, yy = np.meshgrid(xs, ys)
    now = _max_sigma(
        _projection_jacobian(cal.camera, np.stack([xx.ravel(), yy.ravel()], axis=1), cov.basis, clamp=True), cov.cov
    )
    if plan_lens:
        plan, replanned = _planning_calibration(cal, cov, k3_sigma)
        if replanned:
            c = intrinsics_covariance(plan)
            cov = dataclasses.replace(c, noise_px=cov.noise_px, cov=c.cov * (cov.noise_px / c.noise_px) ** 2)
            cal = plan
    camera = cal.camera
    board = cal.board
    f0, f1 = PLACEABLE["fill"]
    t_max, s_max = PLACEABLE["tilt"], PLACEABLE["spin"]
    fills = [f for f in fills if f0 <= f <= f1]
    tilts = [t for t in tilts if abs(t) <= t_max]
    cands, params = _candidate_poses(camera, board, fills, tilts, positions)
    if not cands:
        return None
    outline = _squares_outline(board)
    w, h = camera.size

    r_valid = camera.max_valid_radius()

    def slack(poses) -> np.ndarray:
        # the board must stay inside the image even where the lens is off by margin_sigma sigma,
        # and its outline within the radius where the lens model does not fold back (beyond it
        # the model puts points inside the image that are outside)
        pc = np.concatenate([outline @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3] for T in poses])
        c = project_points(camera, pc)
        with np.errstate(invalid="ignore", divide="ignore"):
            reach = margin_sigma * _largest_sigma(projection_covariance(camera, cov, c))
            folded = ~(np.linalg.norm(pc[:, :2] / pc[:, 2:], axis=1) <= r_valid) | (pc[:, 2] <= 0)
        edge = np.minimum.reduce([c[:, 0], c[:, 1], w - 1 - c[:, 0], h - 1 - c[:, 1]])
        sl = edge - np.where(np.isfinite(reach), reach, 1e6) - 2.0
        return np.where(folded | np.isnan(sl), -1e6, sl).reshape(len(poses), -1)

    safe = np.all(slack(cands) > 0, axis=1)
    if safe.any():
        cands = [c for c, ok in zip(cands, safe, strict=True) if ok]
        params = params[safe]

    def jac_on(g, o=0.0):
        xs, ys = image_grid(camera.size, g)
        xs = (xs - (w - 1) / 2) * (1 + 2 * o) + (w - 1) / 2
        ys = (ys - (h - 1) / 2) * (1 + 2 * o) + (h - 1) / 2
        xx, yy = np.meshgrid(xs, ys)
        return _projection_jacobian(camera, np.stack([xx.ravel(), yy.ravel()], axis=1), cov.basis, clamp=True)

    G_full, G_search = jac_on(grid), jac_on(search_grid, overscan)
    obj = board.object_points()

    def scores(poses, G) -> np.ndarray:
        X = _information_batch(camera, obj, poses, cov.basis)
        return _max_sigma_batch(G, cov.information[None] + X, cov.noise_px)

    coarse = scores(cands, G_search)

    def pose(x):
        return board_pose_towards(camera, board, x[:2], fill=float(np.exp(x[2])), angles=tuple(x[3:6]))

    def objective(x):
        T = pose(x)
        if not np.all(np.isfinite(project_points(camera, outline, T))):
            return 1e9
        bad = float(np.sum(np.clip(-slack([T]), 0, None)))
        return float(scores([T], G_search)[0]) + (1e3 * (1 + bad) if bad > 0 else 0.0)

    # polish the best few with different aim pixels in the continuous pose
    starts: list[int] = []
    for k in np.argsort(coarse):
        if len(starts) >= max(0, int(refine)) or not np.isfinite(coarse[k]):
            break
        if all(np.hypot(*(params[k, :2] - params[j, :2])) > 0.1 * w for j in starts):
            starts.append(int(k))
    bounds = [(0, w - 1), (0, h - 1), (np.log(f0), np.log(f1)), (-t_max, t_max), (-t_max, t_max), (-s_max, s_max)]
    k0 = int(np.argmin(coarse))
    found = [(float(coarse[k0]), params[k0])]
    for k in starts:
        x0 = params[k]
        step = np.array([0.05 * w, 0.05 * h, 0.15, 0.15, 0.15, 0.15])
        simplex = np.vstack([x0, x0 + np.diag(step)])
        simplex = np.clip(simplex, [b[0] for b in bounds], [b[1] for b in bounds])
        res = minimize(
            objective, x0, method="Nelder-Mead", bounds=bounds, options=dict(initial_simplex=simplex, maxfev=150)
        )
        found.append((float(res.fun), res.x))
    found.sort(key=lambda f: f[0])
    x = found[0][1]
    T = pose(x)
    best = float(scores([T], G_full)[0])
    centre = _board_centre(board)
    return ViewSuggestion(
        T_cam_board=T,
        centre_px=project_points(camera, centre[None], T)[0],
        distance_mm=float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3])),
        fill=float(np.exp(x[2])),
        tilt_x=float(x[3]),
        tilt_y=float(x[4]),
        outline_px=project_points(camera, outline, T),
        max_sigma_px=now,
        predicted_max_sigma_px=best,
        n_candidates=len(cands),
        image_size=camera.size,
        spin=float(x[5]),
    )
