"""Binary masks of the arm: clean-up and the signed distance to the outline.

One clean-up, :func:`clean_mask`, with the two rules the estimators use: ``keep="blobs"`` (the
silhouette fit and the tracker: every blob of a useful size, holes filled) and
``keep="border-component"`` (the skeleton: the one component the arm enters the image with).

One convention for every estimator: the signed distance is in pixels, **outside > 0, inside < 0**,
zero on the outline, which lies halfway between a boundary pixel's centre and its outside
neighbour's (so a bilinear lookup puts the zero crossing at the pixel edge). The image border is
not an outline: masks are extended by replication, since the arm continues beyond the image.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "PAD_PX",
    "clean_mask",
    "mask_signed_distance",
    "signed_distance_crop",
    "smooth_distance",
    "touches_border",
]

#: Default padding (px) of the distance images around the image, so points a little beyond the
#: image's edge can still be looked up.
PAD_PX = 48


def _distance(src, mask_size: int = cv2.DIST_MASK_PRECISE) -> np.ndarray:
    """Euclidean distance to the nearest zero pixel (``cv2.DIST_MASK_PRECISE``), deterministic.

    ``mask_size=cv2.DIST_MASK_5`` gives OpenCV's 5x5 chamfer approximation instead.

    OpenCV's precise transform rounds differently depending on the alignment of its output
    buffer (1-ulp differences between calls on the same input, about every other call), which
    made fits depend on the state of the heap. The output is therefore always 64-byte aligned.
    """
    h, w = src.shape
    n = h * w * 4
    buf = np.empty(n + 64, np.uint8)
    o = (-buf.ctypes.data) % 64
    dst = buf[o : o + n].view(np.float32).reshape(h, w)
    cv2.distanceTransform(src, cv2.DIST_L2, mask_size, dst=dst)
    return dst


def _padded(mask, pad, border):
    """The mask as uint8, its outermost ``border`` pixels replaced and ``pad`` pixels added by
    replication from inside (segmentations often lose or smear the outermost pixels)."""
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    b = min(int(border), (min(m.shape) - 1) // 2)
    if b > 0:
        m = np.ascontiguousarray(m[b:-b, b:-b])
    if pad + b:
        m = cv2.copyMakeBorder(m, pad + b, pad + b, pad + b, pad + b, cv2.BORDER_REPLICATE)
    return m


def _mask_box(m, grow):
    """``((R0, R1, C0, C1), (r0, r1, c0, c1))``: the mask's box grown by ``grow`` (clipped, end
    exclusive) and its inclusive bounds; None for an empty mask."""
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(m.any(axis=0))
    r0, r1, c0, c1 = rows[0], rows[-1], cols[0], cols[-1]
    g = int(grow)
    grown = (max(r0 - g, 0), min(r1 + g + 1, m.shape[0]), max(c0 - g, 0), min(c1 + g + 1, m.shape[1]))
    return grown, (r0, r1, c0, c1)


def mask_signed_distance(mask, *, pad: int = PAD_PX, border: int = 3, precise: bool = True) -> np.ndarray:
    """Signed distance to the mask's outline (px, outside > 0), on the image padded by ``pad``.

    The image border is not an outline: the mask is extended by replication before the distance
    transforms, since the arm continues beyond the image. The outermost ``border`` pixels are
    replaced by replication from inside too: a segmentation (or a warp of the mask, as the
    ``mask-noise`` corruption does) that loses them would otherwise draw an outline along the
    image's edge, right through the arm's root.

    Parameters
    ----------
    mask : (H, W) bool ndarray
    pad : int
        Pixels added on every side, by replication.
    border : int
        Outermost pixels replaced by replication from inside.
    precise : bool
        Exact Euclidean distances (default); False uses OpenCV's 5x5 chamfer approximation
        (``cv2.DIST_MASK_5``, within a few per cent), which the skeleton's tube fit was tuned on.

    Returns
    -------
    sdf : (H + 2 pad, W + 2 pad) float32 ndarray
        Pixel ``(u, v)`` of the image is ``sdf[v + pad, u + pad]``.

    Examples
    --------
    >>> m = np.zeros((9, 9), bool); m[3:6, 3:6] = True
    >>> d = mask_signed_distance(m, pad=0, border=0)
    >>> float(d[4, 4]), float(d[4, 0])
    (-1.5, 2.5)
    """
    m = _padded(mask, pad, border)
    mask_size = cv2.DIST_MASK_PRECISE if precise else cv2.DIST_MASK_5
    outside = _distance(1 - m, mask_size)
    sdf = outside - np.float32(0.5)
    if not precise:
        # chamfer distances are float32 sums along OpenCV's scans, whose rounding depends on
        # the image they run on: the whole image, as the skeleton's fit was tuned on
        inside = _distance(m, mask_size)
        sdf[m > 0] = 0.5 - inside[m > 0]
        return sdf
    box = _mask_box(m, 2)
    if box is not None:
        # inside distances only on the mask's box grown by a background ring: the nearest
        # background pixel of an inside pixel is never beyond that ring, so these are the same
        # distances (up to float32 rounding)
        (R0, R1, C0, C1), _ = box
        sub = np.ascontiguousarray(m[R0:R1, C0:C1])
        inside = _distance(sub)
        box = sdf[R0:R1, C0:C1]
        box[sub > 0] = 0.5 - inside[sub > 0]
    return sdf


def smooth_distance(sdf, sigma_px: float, box=None):
    """``sdf`` blurred in place by a Gaussian of ``sigma_px`` (none when 0), and returned.

    A binary mask's outline is a staircase, so its distance image has bumps of about 0.2 px
    along the outline. Looked up bilinearly, they give the fit's cost shallow local minima along
    its flat directions (a distal bend, mostly), and where a solve stops depends on where it
    started: six solves from starts within 0.03 rad of the truth on one clean mask ended up to
    4.3 degrees apart in beta. A blur of 0.7 px takes that below 0.05 and leaves the straight
    ramps of the distance image as they are. ``box = (r0, r1, c0, c1)`` blurs that part only.
    """
    if sigma_px > 0:
        r0, r1, c0, c1 = box if box is not None else (0, sdf.shape[0], 0, sdf.shape[1])
        sdf[r0:r1, c0:c1] = cv2.GaussianBlur(sdf[r0:r1, c0:c1], (0, 0), float(sigma_px), borderType=cv2.BORDER_REPLICATE)
    return sdf


def signed_distance_crop(
    mask, *, pad: int = 48, margin: int = 24, border: int = 3, smooth_px: float = 0.0
) -> np.ndarray:
    """Signed distance to the mask's outline, computed only around the mask (px, outside > 0).

    The same image as :func:`mask_signed_distance` (mask extended
    by replication into the ``pad`` border) inside the mask's bounding box grown by ``margin``,
    where it is exact; outside that box, the distance to the box of the mask (a lower bound of the
    true distance, with the right gradient direction). The distance transforms, most of the fit's
    per-frame set-up, then run on a few per cent of the pixels. ``smooth_px`` blurs the box only
    (see :func:`smooth_distance`).

    Parameters
    ----------
    mask : (H, W) bool ndarray

    Returns
    -------
    sdf : (H + 2 pad, W + 2 pad) float32 ndarray

    Examples
    --------
    >>> m = np.zeros((40, 40), bool); m[10:20, 12:18] = True
    >>> d = signed_distance_crop(m, pad=0, margin=4, border=0)
    >>> float(d[15, 15]), float(d[15, 25]), round(float(d[39, 15]), 1)
    (-2.5, 7.5, 19.5)
    """
    m = _padded(mask, pad, border)
    Hp, Wp = m.shape
    box = _mask_box(m, margin)
    if box is None:
        raise ValueError("mask is empty")
    (R0, R1, C0, C1), (r0, r1, c0, c1) = box
    sub = np.ascontiguousarray(m[R0:R1, C0:C1])
    inside = _distance(sub)
    outside = _distance(1 - sub)
    dy = np.maximum(np.maximum(r0 - np.arange(Hp), np.arange(Hp) - r1), 0).astype(np.float32)
    dx = np.maximum(np.maximum(c0 - np.arange(Wp), np.arange(Wp) - c1), 0).astype(np.float32)
    sdf = np.sqrt(dy[:, None] ** 2 + dx[None, :] ** 2) - np.float32(0.5)
    sdf[R0:R1, C0:C1] = smooth_distance(np.where(sub > 0, 0.5 - inside, outside - 0.5), smooth_px)
    return sdf


def touches_border(mask) -> bool:
    """Whether any pixel of the mask lies on the image border.

    >>> m = np.zeros((4, 5), bool); m[1:3, 1:3] = True
    >>> touches_border(m), touches_border(m | (np.arange(5) == 4))
    (False, True)
    """
    m = np.asarray(mask)
    return bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


def clean_mask(
    mask,
    *,
    keep: str = "blobs",
    min_blob_px: int = 60,
    border: int = 3,
    max_hole_px: int = 80,
) -> np.ndarray:
    """The mask with stray blobs removed and holes filled.

    Parameters
    ----------
    mask : (H, W) array_like
        Non-zero on the robot.
    keep : {"blobs", "border-component"}
        ``"blobs"`` (the silhouette fit's rule): every 8-connected blob of at least
        ``min_blob_px`` pixels (the largest always), enclosed holes filled. The outermost
        ``border`` pixels are first replicated from inside (see :func:`mask_signed_distance`): a
        strip of lost pixels along the image's edge would otherwise connect the holes near the
        arm's root to the background, and they would stay open; holes of fewer than
        ``max_hole_px`` pixels that still touch the image's edge are filled as well.
        ``"border-component"`` (the skeleton's rule): the one component with the most pixels on
        the image border (the arm enters from its root side), or the largest where none touches
        the border, with every hole filled; ``min_blob_px``, ``border`` and ``max_hole_px`` do
        not apply. Whether it touches the border is :func:`touches_border` of the result.

    Returns
    -------
    (H, W) bool ndarray
        Empty when the input is empty.

    Examples
    --------
    >>> m = np.zeros((8, 8), bool); m[2:8, 3:6] = True; m[4, 4] = False  # an arm with a hole
    >>> m[2:4, 0:2] = True  # and a blob with fewer pixels on the border
    >>> out = clean_mask(m, keep="border-component")
    >>> bool(out[4, 4]), bool(out[2, 1])
    (True, False)
    """
    if keep == "border-component":
        return _border_component(mask)
    if keep != "blobs":
        raise ValueError(f"keep must be 'blobs' or 'border-component', got {keep!r}")
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    b = min(int(border), (min(m.shape) - 1) // 2)
    if b > 0:
        m = cv2.copyMakeBorder(np.ascontiguousarray(m[b:-b, b:-b]), b, b, b, b, cv2.BORDER_REPLICATE)
    H, W = m.shape
    x, y, w, h = cv2.boundingRect(m)
    out = np.zeros((H, W), dtype=bool)
    if w == 0 or h == 0:
        return out
    R0, R1, C0, C1 = max(y - 1, 0), min(y + h + 1, H), max(x - 1, 0), min(x + w + 1, W)
    sub = np.ascontiguousarray(m[R0:R1, C0:C1])
    n, lab, stats, _ = cv2.connectedComponentsWithStats(sub, connectivity=8)
    if n > 2:
        sizes = stats[:, cv2.CC_STAT_AREA]
        big = sizes >= min(min_blob_px, sizes[1:].max())
        big[0] = False
        sub = big[lab].astype(np.uint8)
    # background pieces (4-connected): those reaching the grown margin inside the image are the
    # outside; those reaching only the image's edge are the outside unless smaller than
    # max_hole_px; the rest are holes
    n, lab, stats, _ = cv2.connectedComponentsWithStats(1 - sub, connectivity=4)
    fill = np.ones(n, dtype=bool)
    fill[0] = False  # label 0: the mask itself
    inner, edge = [], []
    for side, at_edge in ((lab[0], R0 == 0), (lab[-1], R1 == H), (lab[:, 0], C0 == 0), (lab[:, -1], C1 == W)):
        (edge if at_edge else inner).append(side)
    if edge:
        on_edge = np.unique(np.concatenate(edge))
        fill[on_edge[stats[on_edge, cv2.CC_STAT_AREA] >= max_hole_px]] = False
    if inner:
        fill[np.unique(np.concatenate(inner))] = False
    fill[0] = False
    out[R0:R1, C0:C1] = (sub > 0) | fill[lab]
    return out


def _border_component(mask) -> np.ndarray:
    """:func:`clean_mask` with ``keep="border-component"``."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must have shape (H, W), got {m.shape}")
    m8 = (m > 0).astype(np.uint8)
    H, W = m8.shape
    bx, by, bw, bh = cv2.boundingRect(m8)  # label only the box around the non-zero pixels
    if bw == 0 or bh == 0:
        return np.zeros(m.shape, bool)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m8[by : by + bh, bx : bx + bw], connectivity=8)
    edges = [labels[:, 0]] if bx == 0 else []
    edges += [labels[:, -1]] if bx + bw == W else []
    edges += [labels[0]] if by == 0 else []
    edges += [labels[-1]] if by + bh == H else []
    counts = np.bincount(np.concatenate(edges), minlength=n) if edges else np.zeros(n, int)
    counts[0] = 0
    if counts.max() > 0:
        k = int(np.argmax(counts))
    else:
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = stats[k, :4]
    comp = (labels[y : y + h, x : x + w] == k).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(comp)
    cv2.drawContours(filled, contours, -1, 1, thickness=-1)
    out = np.zeros(m.shape, bool)
    out[by + y : by + y + h, bx + x : bx + x + w] = filled > 0
    return out
