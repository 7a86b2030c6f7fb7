"""How far apart two lens models are: the displacement of each pixel's ray between them.

The displacement at a pixel ``u`` is ``project_b(unproject_a(u)) - u``: where the ray that
camera A sees at ``u`` lands in camera B, the camera frame held fixed (no rotation is fitted
between the two, unlike mrcal's ``projection_diff``; a rotation is available as an option for
comparing calibrations whose camera frames are known to differ). Used to compare two
calibrations of one camera, a cross-validation split of the views, or an estimate with the
truth on synthetic data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poseflex_classic.camera import Camera

__all__ = ["CameraDiff", "camera_difference", "lens_displacement", "plot_camera_diff"]


def lens_displacement(camera_a: Camera, camera_b: Camera, uv_px, *, R_b_a=None) -> np.ndarray:
    """``(N, 2)`` displacement, px, of the ray behind each pixel of ``camera_a`` in ``camera_b``.

    Parameters
    ----------
    camera_a, camera_b : Camera
    uv_px : (N, 2) array_like
        Pixels of ``camera_a``.
    R_b_a : (3, 3) array_like, optional
        A rotation from A's camera frame to B's; default the identity (frame held fixed).

    Examples
    --------
    >>> a = Camera.from_focal(100.0, 64, 48)
    >>> b = a.replace(K=a.K + [[0, 0, 0.5], [0, 0, 0], [0, 0, 0]])
    >>> lens_displacement(a, b, [[10.0, 20.0]]).round(6).tolist()
    [[0.5, 0.0]]
    """
    from poseflex_classic.camera import project_points, undistort_points

    uv = np.asarray(uv_px, float)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv_px must have shape (N, 2), got {uv.shape}")
    xy = undistort_points(camera_a, uv)
    p = np.hstack([xy, np.ones((xy.shape[0], 1))])
    if R_b_a is not None:
        p = p @ np.asarray(R_b_a, float).T
    return project_points(camera_b, p) - uv


@dataclass(frozen=True, eq=False)
class CameraDiff:
    """The displacement between two lens models on a grid over the central part of the image.

    Attributes
    ----------
    x_px : (cols,) ndarray
    y_px : (rows,) ndarray
    displacement_px : (rows, cols, 2) ndarray
    central : float
        The fraction of the image (per axis) the grid spans.
    R_b_a : (3, 3) ndarray
        The rotation applied (identity unless fitted).
    """

    x_px: np.ndarray
    y_px: np.ndarray
    displacement_px: np.ndarray
    central: float
    R_b_a: np.ndarray

    @property
    def norm_px(self) -> np.ndarray:
        return np.linalg.norm(self.displacement_px, axis=-1)

    @property
    def max_px(self) -> float:
        return float(np.max(self.norm_px))

    @property
    def p95_px(self) -> float:
        return float(np.percentile(self.norm_px, 95))

    @property
    def median_px(self) -> float:
        return float(np.median(self.norm_px))


def camera_difference(
    camera_a: Camera,
    camera_b: Camera,
    *,
    central: float = 0.9,
    grid: tuple[int, int] = (80, 60),
    fit_rotation: bool = False,
) -> CameraDiff:
    """The displacement between two lens models of the same image size.

    Parameters
    ----------
    camera_a, camera_b : Camera
    central : float
        The grid spans the central ``central`` of the image per axis (0.9: the central 90 %).
    grid : (cols, rows)
    fit_rotation : bool
        Turn the rays by the rotation that best aligns the models first (mrcal's
        ``projection_diff``); off by default, the camera frame held fixed.

    Returns
    -------
    CameraDiff

    Examples
    --------
    >>> a = Camera.from_focal(100.0, 64, 48, dist=(-0.1, 0, 0, 0, 0))
    >>> camera_difference(a, a).max_px < 1e-6
    True
    """
    if camera_a.size != camera_b.size:
        raise ValueError(
            f"camera_b: image size {camera_b.width}x{camera_b.height} differs from camera_a's "
            f"{camera_a.width}x{camera_a.height}"
        )
    if not 0 < central <= 1:
        raise ValueError(f"central must be in (0, 1], got {central}")
    gx, gy = (int(g) for g in grid)
    if gx < 2 or gy < 2:
        raise ValueError(f"grid must be at least 2x2, got {grid}")
    w, h = camera_a.size
    mx, my = (1 - central) / 2 * (w - 1), (1 - central) / 2 * (h - 1)
    xs, ys = np.linspace(mx, w - 1 - mx, gx), np.linspace(my, h - 1 - my, gy)
    xx, yy = np.meshgrid(xs, ys)
    uv = np.stack([xx.ravel(), yy.ravel()], axis=1)
    R = np.eye(3)
    if fit_rotation:
        import cv2
        from scipy.optimize import least_squares

        def resid(rvec):
            return lens_displacement(camera_a, camera_b, uv, R_b_a=cv2.Rodrigues(rvec)[0]).ravel()

        R = cv2.Rodrigues(least_squares(resid, np.zeros(3), x_scale=1e-3).x)[0]
    d = lens_displacement(camera_a, camera_b, uv, R_b_a=R)
    return CameraDiff(xs, ys, d.reshape(gy, gx, 2), float(central), R)


def plot_camera_diff(diff: CameraDiff, path, *, title: str = "") -> Path:
    """Write the displacement map (colour: its length, px; arrows: its direction) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    n = diff.norm_px
    x, y = diff.x_px, diff.y_px
    fig, ax = plt.subplots(figsize=(7, 7 * (y[-1] - y[0]) / max(x[-1] - x[0], 1) + 0.8))
    im = ax.imshow(n, extent=(x[0], x[-1], y[-1], y[0]), cmap="viridis", vmin=0)
    step = max(1, len(x) // 16)
    d = diff.displacement_px[::step, ::step]
    xx, yy = np.meshgrid(x[::step], y[::step])
    ax.quiver(xx, yy, d[..., 0], -d[..., 1], color="w", width=0.003)
    fig.colorbar(im, ax=ax, label="displacement (px)", shrink=0.8)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(
        (title + "\n" if title else "")
        + f"central {100 * diff.central:.0f} %: max {diff.max_px:.3f} px, p95 {diff.p95_px:.3f} px"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
