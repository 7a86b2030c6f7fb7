"""The skeleton of an arm mask as a pixel graph, and its main path from root to tip.

Thinning (``skimage.morphology.skeletonize``) runs on the mask's bounding box only, down-sampled
when the box is large; where the mask touches the image border the crop is padded by replicating
the border, so the skeleton runs straight out of the image instead of forking into the image's
corners. The skeleton pixels become an 8-connected graph (:func:`skan.csr.pixel_graph`, edge
weights 1 and sqrt 2); the main path runs from the root (where the mask crosses the border, or
its wider end) to the pixel farthest from it along the graph (Dijkstra), which prunes every spur
and walks through loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse.csgraph import dijkstra
from skan.csr import pixel_graph
from skimage.morphology import skeletonize

__all__ = ["SkeletonPath", "arc_length_px", "skeleton_path"]


@dataclass(frozen=True, eq=False)
class SkeletonPath:
    """The main path of a mask's skeleton.

    Attributes
    ----------
    uv_px : (K, 2) ndarray
        Path pixels from the root end to the tip, inside the image (u, v); K >= 2.
    root_on_border : bool
        True when the root end is where the mask crosses the image border.
    tip_on_border : bool
        True when the tip end also reaches the border (the tip is out of view).
    scale : int
        Down-sampling factor the thinning ran at.
    n_skeleton : int
        Number of skeleton pixels (all branches).
    """

    uv_px: np.ndarray
    root_on_border: bool
    tip_on_border: bool
    scale: int
    n_skeleton: int


def arc_length_px(uv_px) -> np.ndarray:
    """Cumulative length (px) along a polyline ``(K, 2)``, starting at 0.

    >>> arc_length_px([[0, 0], [3, 4], [3, 5]]).tolist()
    [0.0, 5.0, 6.0]
    """
    uv = np.asarray(uv_px, dtype=float)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])


def _pixel_graph(sk: np.ndarray):
    """8-connected graph of skeleton pixels: coordinates (N, 2) rows/cols (raster order) and a
    CSR matrix of the distances between neighbours."""
    graph, index = pixel_graph(sk, mask=sk, connectivity=2)
    return np.column_stack(np.unravel_index(index, sk.shape)), graph


def _padded_crop(m: np.ndarray, on_border: bool | None):
    """The mask's box, extended outward where it crosses the border, with a background ring.

    Returns the padded crop (uint8), the image position (row, col) of its top-left pixel and the
    side the root crosses (or None); None for an empty mask.
    """
    H, W = m.shape
    bx, by, bw, bh = cv2.boundingRect(m.view(np.uint8))
    if bw == 0 or bh == 0:
        return None
    y0, y1, x0, x1 = by, by + bh, bx, bx + bw
    crop = m[y0:y1, x0:x1].astype(np.uint8)
    touch = {
        "top": y0 == 0 and crop[0].any(),
        "bottom": y1 == H and crop[-1].any(),
        "left": x0 == 0 and crop[:, 0].any(),
        "right": x1 == W and crop[:, -1].any(),
    }
    if on_border is None:
        on_border = any(touch.values())
    # where the mask crosses the border, extend it outward so the skeleton leaves straight
    runs = {
        "top": int(crop[0].sum()) if touch["top"] else 0,
        "bottom": int(crop[-1].sum()) if touch["bottom"] else 0,
        "left": int(crop[:, 0].sum()) if touch["left"] else 0,
        "right": int(crop[:, -1].sum()) if touch["right"] else 0,
    }
    root_side = max(runs, key=runs.get) if on_border and max(runs.values()) > 0 else None
    pads = {k: (v // 2 + 4 if v else 0) for k, v in runs.items()}
    padded = cv2.copyMakeBorder(
        crop, pads["top"], pads["bottom"], pads["left"], pads["right"], cv2.BORDER_REPLICATE
    )
    # one background pixel around everything, so thinning has an outside
    padded = cv2.copyMakeBorder(padded, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return padded, (y0 - pads["top"] - 1, x0 - pads["left"] - 1), root_side


def _thin(padded: np.ndarray, max_pixels: int, min_scale: int = 1):
    """Skeleton of the padded crop, down-sampled by the smallest integer factor (at least
    ``min_scale``) that leaves at most ``max_pixels`` pixels; the skeleton (bool) and the factor."""
    scale = max(int(min_scale), 1)
    while padded.size / scale**2 > max_pixels:
        scale += 1
    if scale > 1:
        small = cv2.resize(
            padded * 255,
            (max(1, padded.shape[1] // scale), max(1, padded.shape[0] // scale)),
            interpolation=cv2.INTER_AREA,
        )
        small = small >= 128
    else:
        small = padded > 0
    return skeletonize(small), scale


def _wider_end(graph, m, u, v) -> int:
    """With no border to start from: the end of the graph's longest path with the wider mask
    around it (mean distance to the outline over the skeleton within 10 px of each end)."""
    H, W = m.shape
    d0 = dijkstra(graph, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da = dijkstra(graph, indices=a)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    dt = cv2.distanceTransform(np.pad(m.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    widths = []
    for row in dijkstra(graph, indices=[a, b]):
        near = row <= 10
        vv = np.clip(np.round(v[near]).astype(int), 0, H - 1)
        uu = np.clip(np.round(u[near]).astype(int), 0, W - 1)
        widths.append(float(dt[vv, uu].mean()))
    return a if widths[0] >= widths[1] else b


def skeleton_path(
    mask, *, on_border: bool | None = None, max_pixels: int = 30000, min_scale: int = 1
) -> SkeletonPath | None:
    """Main path of the skeleton of a (clean) arm mask, root end first.

    Parameters
    ----------
    mask : (H, W) bool ndarray
        One connected component (see :func:`poseflex_classic.flex.mask.clean_mask`).
    on_border : bool, optional
        Whether the mask touches the image border (computed when None).
    max_pixels : int
        The bounding box is down-sampled by an integer factor until it holds at most this many
        pixels before thinning (thinning time grows with the box's area).
    min_scale : int
        The least down-sampling factor (a wide tube keeps its shape at a coarser grid).

    Returns
    -------
    SkeletonPath or None
        None for an empty mask, a skeleton of fewer than two pixels, or a path with fewer than
        two pixels inside the image.

    Examples
    --------
    >>> m = np.zeros((40, 20), bool); m[10:40, 8:13] = True   # a bar entering from the bottom
    >>> p = skeleton_path(m)
    >>> p.root_on_border, bool(p.uv_px[0, 1] > p.uv_px[-1, 1])
    (True, True)
    """
    m = np.asarray(mask, bool)
    H, W = m.shape
    crop = _padded_crop(m, on_border)
    if crop is None:
        return None
    padded, (off_r, off_c), root_side = crop
    sk, scale = _thin(padded, max_pixels, min_scale)
    n_sk = int(sk.sum())
    if n_sk < 2:
        return None
    rc, graph = _pixel_graph(sk)
    # image coordinates of every skeleton pixel (centre of the down-sampled cell)
    v = rc[:, 0] * scale + (scale - 1) / 2.0 + off_r
    u = rc[:, 1] * scale + (scale - 1) / 2.0 + off_c
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    if root_side is not None:
        # the root: the skeleton pixel farthest out on the root side, beyond the border
        key = {"bottom": v, "top": -v, "right": u, "left": -u}[root_side]
        root = int(np.argmax(key))
    else:
        root = _wider_end(graph, m, u, v)
    dist, pred = dijkstra(graph, indices=root, return_predecessors=True)
    dist = np.where(np.isfinite(dist), dist, -1.0)
    # tip: the farthest skeleton pixel inside the image
    tip = int(np.argmax(np.where(inside, dist, -1.0)))
    path = [tip]
    while path[-1] != root and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    uv = np.column_stack([u[path], v[path]])[inside[path]]
    if len(uv) < 2:
        return None
    tu, tv = uv[-1]
    margin = 1.5 * scale
    tip_out = bool(tu <= margin or tv <= margin or tu >= W - 1 - margin or tv >= H - 1 - margin)
    return SkeletonPath(uv, root_side is not None, tip_out, scale, n_sk)
