"""Reading a calibration: a text summary and PNG plots.

Coverage is reported two ways: the fraction of cells of a grid over the image that hold at
least one detected corner (corners near the edges are what pin down distortion), and the four
per-view quantities ROS ``camera_calibration`` shows while collecting views: X and Y (where the
board sits, 0..1), size (the board's area relative to the image) and skew (how tilted it is),
with the spread each reaches against ROS's targets (0.7, 0.7, 0.4, 0.5).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._solve import Calibration

__all__ = [
    "format_report",
    "grid_coverage",
    "plot_report",
    "plot_uncertainty",
    "ros_coverage",
    "uncertainty_lines",
    "view_params",
]

ROS_RANGES = {"X": 0.7, "Y": 0.7, "size": 0.4, "skew": 0.5}


def grid_coverage(
    uv_px: np.ndarray, image_size: tuple[int, int], grid: tuple[int, int] = (8, 6)
) -> np.ndarray:
    """Corner counts in a ``grid = (cols, rows)`` of cells over the image, shape ``(rows, cols)``.

    Examples
    --------
    >>> grid_coverage(np.array([[1.0, 1.0], [99.0, 49.0]]), (100, 50), (2, 1)).tolist()
    [[1, 1]]
    """
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    w, h = image_size
    gx, gy = grid
    if gx < 1 or gy < 1:
        raise ValueError(f"grid must have positive cells, got {grid}")
    cx = np.clip((uv[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((uv[:, 1] / h * gy).astype(int), 0, gy - 1)
    counts = np.zeros((gy, gx), dtype=int)
    np.add.at(counts, (cy, cx), 1)
    return counts


def _angle(a, b, c) -> float:
    ab, cb = a - b, c - b
    cos = np.dot(ab, cb) / (np.linalg.norm(ab) * np.linalg.norm(cb))
    return float(np.arccos(np.clip(cos, -1, 1)))


def view_params(outline_px: np.ndarray, image_size: tuple[int, int]) -> dict:
    """ROS's X, Y, size, skew of one view from the board outline ``(4, 2)`` (TL, TR, BR, BL)."""
    q = np.asarray(outline_px, float).reshape(4, 2)
    w, h = image_size
    a, b, c, d = q

    def cross(p, q):
        return p[0] * q[1] - p[1] * q[0]

    area = 0.5 * abs(cross(b - a, c - a)) + 0.5 * abs(cross(c - a, d - a))
    border = np.sqrt(area)
    x = min(1.0, max(0.0, (q[:, 0].mean() - border / 2) / (w - border)))
    y = min(1.0, max(0.0, (q[:, 1].mean() - border / 2) / (h - border)))
    size = np.sqrt(area / (w * h))
    skew = min(1.0, 2.0 * abs(np.pi / 2 - _angle(a, b, c)))
    return {"X": float(x), "Y": float(y), "size": float(size), "skew": float(skew)}


def _outline(cal: Calibration, view) -> np.ndarray:
    """The board's outer corners in a view, mapped through the fitted pose and intrinsics."""
    import cv2

    obj = cal.board.outline_mm()
    proj, _ = cv2.projectPoints(
        obj.reshape(-1, 1, 3), view.rvec, view.tvec, cal.camera.K, cal.camera.dist
    )
    return proj.reshape(-1, 2)


def ros_coverage(cal: Calibration) -> dict:
    """Per-quantity ``(min, max, progress)`` over the views, progress as ROS computes it."""
    params = [view_params(_outline(cal, v), cal.camera.size) for v in cal.views]
    out = {}
    for k, rng in ROS_RANGES.items():
        vals = np.array([p[k] for p in params])
        lo, hi = float(vals.min()), float(vals.max())
        out[k] = (lo, hi, float(min(1.0, (hi - lo) / rng)))
    return out


def uncertainty_lines(cal: Calibration, *, grid: tuple[int, int] = (8, 6), next_view=True) -> list[str]:
    """The report's projection-uncertainty section: a coarse grid, the uncertain region, the
    next view to take, and a hint when a chessboard leaves the image corners uncovered.

    ``next_view``: True to search for it, False to leave it out, or a ready
    :class:`ViewSuggestion` (or None).
    """
    from ._uncertainty import (
        corner_cell_gaps,
        projection_uncertainty,
        suggest_next_view,
        uncertain_region,
    )

    cov = cal.covariance
    if cov is None:
        return []
    w, h = cal.camera.size
    umap = projection_uncertainty(cal, covariance=cov)
    coarse = _coarse_sigma(cal, cov, grid)
    lines = [
        "",
        "projection uncertainty (one sigma, px: the largest displacement in any direction of "
        "where a camera-frame ray lands; full covariance of the intrinsics, board poses "
        f"marginalised, camera frame held fixed; corner noise {cov.noise_px:.4f} px):",
        f"  at the centres of a {grid[0]}x{grid[1]} grid (columns: u px, rows: v px)",
        "        " + " ".join(f"{(i + 0.5) * w / grid[0]:6.0f}" for i in range(grid[0])),
    ]
    for j, row in enumerate(coarse):
        lines.append(f"  {(j + 0.5) * h / grid[1]:5.0f} " + " ".join(f"{x:6.3f}" for x in row))
    lines.append(
        f"  over a {len(umap.x_px)}x{len(umap.y_px)} grid to the image edges: median "
        f"{np.median(umap.sigma_px):.3f} px, largest {umap.max_sigma_px:.3f} px"
    )
    if cov.rank_deficient:
        lines.append("  some combination of intrinsics is not determined by the views (sigma inf)")
    region = uncertain_region(umap, cal.uncertainty_threshold_px)
    lines.append("  " + region.describe())
    if region and region.central_fraction > 0:
        lines.append("  WARNING: the uncertain region reaches the central 90 % of the image")
    sugg = suggest_next_view(cal, covariance=cov) if next_view is True else (next_view or None)
    if sugg is not None:
        lines.append("next view: " + sugg.describe())
    gaps = corner_cell_gaps(cal, grid)
    if gaps and cal.board.kind == "chessboard":
        c, r = cal.board.pattern_size
        sq = cal.board.square_mm
        lines.append(
            f"image corners without board corners: {', '.join(gaps)} (corner cells of the "
            f"{grid[0]}x{grid[1]} grid). A chessboard is found only when it is seen whole, so "
            "it rarely reaches them; a ChArUco board is detected in part and does, e.g. "
            f"`poseflex board --board charuco:{c + 1}x{r + 1}:{sq:g}:{0.75 * sq:g}:DICT_5X5_250`"
        )
    return lines


def _coarse_sigma(cal: Calibration, cov, grid: tuple[int, int]) -> np.ndarray:
    from ._uncertainty import _largest_sigma, projection_covariance

    w, h = cal.camera.size
    gx, gy = grid
    xx, yy = np.meshgrid((np.arange(gx) + 0.5) * w / gx - 0.5, (np.arange(gy) + 0.5) * h / gy - 0.5)
    C = projection_covariance(cal.camera, cov, np.stack([xx.ravel(), yy.ravel()], axis=1))
    return _largest_sigma(C).reshape(gy, gx)


def format_report(
    cal: Calibration, *, grid: tuple[int, int] = (8, 6), next_view=True
) -> str:
    """A summary a person can read: intrinsics with one sigma, views, outliers, coverage, and
    the projection uncertainty with the next view to take (see :func:`uncertainty_lines`)."""
    cam, std = cal.camera, cal.std
    lines = [
        f"calibration of {cam.width}x{cam.height} images, board {cal.board.spec}",
        f"model: {cal.model_name} (OpenCV flags {cal.flags})"
        + (", board points released" if cal.release_object else ""),
        f"RMS reprojection error: {cal.rms_px:.4f} px over {len(cal.views)} views, "
        f"{sum(v.ids.size for v in cal.views)} corners",
        "",
        "intrinsics (one sigma):",
    ]
    for n, v in (("fx", cam.fx), ("fy", cam.fy), ("cx", cam.cx), ("cy", cam.cy)):
        lines.append(f"  {n:3s} = {v:10.4f} +- {std.get(n, float('nan')):.4f} px")
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    for n, v in zip(names, cam.dist, strict=False):
        s = std.get(n)
        lines.append(f"  {n:3s} = {v:10.6f}" + (f" +- {s:.6f}" if s is not None else "  (fixed)"))
    if cal.cv_scores:
        lines += ["", "model selection (held-out RMS by cross-validation; training RMS):"]
        for name, cv, tr in cal.cv_scores:
            mark = "  <- chosen" if name == cal.model_name else ""
            lines.append(f"  {name:28s} {cv:8.4f} px  {tr:8.4f} px{mark}")
    lines += ["", "per-view RMS (px):"]
    worst = cal.worst_view
    for v in cal.views:
        mark = "  <- worst" if v is worst else ""
        lines.append(f"  {v.rms_px:7.4f}  {v.source}{mark}")
    out_views = [o for o in cal.outliers if o.kind == "view"]
    out_pts = [o for o in cal.outliers if o.kind == "point"]
    if out_views or out_pts:
        lines += ["", f"outliers: {len(out_views)} views, {len(out_pts)} corners"]
        lines += [f"  {o.source}: {o.reason}" for o in out_views]
        lines += [f"  {o.source}: {o.reason}" for o in out_pts[:20]]
        if len(out_pts) > 20:
            lines.append(f"  ... and {len(out_pts) - 20} more corners")
    if cal.rejected:
        lines += ["", f"images not used ({len(cal.rejected)}):"]
        lines += [f"  {s}: {r}" for s, r in cal.rejected]
    dets = [d for d in cal.detections if d.ok]
    if dets:
        by: dict[str, int] = {}
        for d in dets:
            by[d.detector] = by.get(d.detector, 0) + 1
        lines += ["", "detectors: " + ", ".join(f"{k} {v}" for k, v in sorted(by.items()))]
    uv = np.concatenate([v.uv_px for v in cal.views])
    counts = grid_coverage(uv, cam.size, grid)
    lines += [
        "",
        f"coverage: corners in {np.count_nonzero(counts)} of {counts.size} cells of a "
        f"{grid[0]}x{grid[1]} grid ({100 * np.count_nonzero(counts) / counts.size:.0f} %)",
    ]
    for row in counts:
        lines.append("  " + " ".join("#" if c else "." for c in row))
    cov = ros_coverage(cal)
    lines.append("ROS coverage (min..max, progress to ROS's target range):")
    for k, (lo, hi, prog) in cov.items():
        lines.append(f"  {k:5s} {lo:5.2f}..{hi:5.2f}  {100 * prog:3.0f} %")
    lines += uncertainty_lines(cal, grid=grid, next_view=next_view)
    if cal.warnings:
        lines += ["", "warnings:"]
        lines += [f"  {w}" for w in cal.warnings]
    return "\n".join(lines) + "\n"


def _image_axes(ax, w, h):
    """Axes in image pixels: x right, y down, square pixels."""
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_report(
    cal: Calibration, out_dir, *, prefix: str = "calib", next_view=None
) -> list[Path]:
    """Write per-view errors, residual vectors, coverage and projection-uncertainty plots as
    PNG; return their paths. ``next_view``: a :class:`ViewSuggestion` to draw on the map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    w, h = cal.camera.size
    flagged = {o.source for o in cal.outliers if o.kind == "view"}

    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(cal.views)), 3.5))
    names = [
        Path(v.source.split("#")[0]).name + (v.source.split("#")[1:] or [""])[0] for v in cal.views
    ]
    colors = ["tab:red" if v.source in flagged else "tab:blue" for v in cal.views]
    ax.bar(range(len(cal.views)), [v.rms_px for v in cal.views], color=colors)
    ax.axhline(cal.rms_px, color="k", lw=1, ls="--", label=f"overall {cal.rms_px:.3f} px")
    ax.set_xticks(range(len(cal.views)), names, rotation=70, fontsize=7)
    ax.set_ylabel("view RMS (px)")
    ax.set_title("per-view reprojection error (red: outlier)")
    ax.legend()
    paths.append(_save(plt, fig, out_dir / f"{prefix}_view_errors.png"))

    fig, ax = plt.subplots(figsize=(7, 7 * h / w))
    uv = np.concatenate([v.uv_px for v in cal.views])
    res = np.concatenate([v.residual_px for v in cal.views])
    scale = 0.05 * w / max(float(np.percentile(np.linalg.norm(res, axis=1), 95)), 1e-9)
    ax.quiver(
        uv[:, 0],
        uv[:, 1],
        res[:, 0],
        res[:, 1],
        angles="xy",
        scale_units="xy",
        scale=1 / scale,
        width=0.002,
    )
    _image_axes(ax, w, h)
    ax.set_title(f"residuals (projected - detected), x{scale:.0f}")
    paths.append(_save(plt, fig, out_dir / f"{prefix}_residuals.png"))

    fig, ax = plt.subplots(figsize=(7, 7 * h / w))
    counts = grid_coverage(uv, (w, h))
    ax.imshow(counts > 0, extent=(0, w, h, 0), cmap="Greens", alpha=0.35, vmin=0, vmax=1.5)
    for v in cal.views:
        ax.plot(v.uv_px[:, 0], v.uv_px[:, 1], ".", ms=2)
    _image_axes(ax, w, h)
    ax.set_title(f"coverage: {np.count_nonzero(counts)} of {counts.size} cells")
    paths.append(_save(plt, fig, out_dir / f"{prefix}_coverage.png"))
    if cal.covariance is not None:
        paths.append(plot_uncertainty(cal, out_dir / f"{prefix}_uncertainty.png", next_view=next_view))
    return paths


def plot_uncertainty(cal: Calibration, path, *, next_view=None, grid=(80, 60)) -> Path:
    """The one-sigma projection uncertainty over the image, with the observed corners, the
    threshold's contour and, if given, the suggested next view's outline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._uncertainty import projection_uncertainty

    umap = projection_uncertainty(cal, grid=grid, covariance=cal.covariance)
    w, h = cal.camera.size
    thr = cal.uncertainty_threshold_px
    fig, ax = plt.subplots(figsize=(7.5, 7 * h / w + 0.6))
    s = umap.sigma_px
    vmax = float(np.percentile(s[np.isfinite(s)], 99)) if np.isfinite(s).any() else 1.0
    im = ax.imshow(s, extent=(0, w - 1, h - 1, 0), cmap="magma", vmin=0, vmax=max(vmax, thr))
    if np.nanmin(s) < thr < np.nanmax(s[np.isfinite(s)]):
        ax.contour(umap.x_px, umap.y_px, s, levels=[thr], colors="c", linewidths=1.2)
    uv = np.concatenate([v.uv_px for v in cal.views])
    ax.plot(uv[:, 0], uv[:, 1], ".", ms=1.5, color="w", alpha=0.6)
    if next_view is not None:
        o = np.vstack([next_view.outline_px, next_view.outline_px[:1]])
        ax.plot(o[:, 0], o[:, 1], "-", color="lime", lw=1.5, label="suggested next view")
        ax.legend(loc="lower right", fontsize=8)
    fig.colorbar(im, ax=ax, label="one-sigma projection uncertainty (px)", shrink=0.8)
    _image_axes(ax, w, h)
    ax.set_title(
        f"projection uncertainty (camera frame fixed): max {umap.max_sigma_px:.2f} px; "
        f"cyan: {thr:.2f} px",
        fontsize=10,
    )
    return _save(plt, fig, Path(path))
