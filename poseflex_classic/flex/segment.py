"""Classical colour segmentation of the arm in endoscopic images.

The arm is grey metal and textureless; the tissue around it is reddish. So the arm is where the
colour has little chroma. The segmenter

1. measures chroma per pixel as HSV-style saturation ``(max - min) / max`` of the lightly
   smoothed RGB image, so it does not depend on the scene's brightness;
2. picks the threshold automatically with Otsu's method on that chroma (the image is close to
   two-class: grey arm, red tissue), within a sanity band;
3. cleans the binary map with an opening and a closing (elliptic kernels);
4. keeps the connected component that enters from the arm's root side: the one nearest to
   ``root_uv`` (where the arm enters the view) or, without it, the one with most pixels on the
   image border; holes are filled.

It is used only for frames that come without a mask.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["chroma", "iou", "segment_arm"]


def chroma(image) -> np.ndarray:
    """Saturation ``(max - min) / max`` of an RGB (or BGR) uint8 image, float32 in [0, 1].

    Examples
    --------
    >>> img = np.array([[[200, 100, 100], [120, 120, 120]]], np.uint8)
    >>> chroma(img).round(2).tolist()
    [[0.5, 0.0]]
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    f = img.astype(np.float32)
    mx = f.max(axis=2)
    mn = f.min(axis=2)
    return (mx - mn) / np.maximum(mx, 1.0)


def _otsu(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of values in [0, 1]: the upper edge of the last background bin.

    The same split as ``skimage.filters.threshold_otsu(hist=(counts, centres))`` (the tests
    check it), written out because scikit-image accumulates the class weights in float32: their
    products lose about 1e-7 of relative precision, enough to pick the neighbouring bin where
    two splits are nearly as good (9 of 240 rendered frames, masks 3-17 pixels apart), and it
    raises on a one-valued histogram.
    """
    hist, edges = np.histogram(values, bins=bins, range=(0.0, 1.0))
    hist = hist.astype(float)
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    w1 = w0[-1] - w0
    m0 = np.cumsum(hist * centres)
    mu0 = m0 / np.maximum(w0, 1)
    mu1 = (m0[-1] - m0) / np.maximum(w1, 1)
    between = w0 * w1 * (mu0 - mu1) ** 2
    return float(edges[int(np.argmax(between)) + 1])


def segment_arm(
    image,
    *,
    root_uv=None,
    threshold: float | None = None,
    band: tuple[float, float] = (0.12, 0.45),
    kernel_px: int = 5,
    min_area: int = 200,
) -> np.ndarray:
    """Binary mask of the grey arm in a reddish endoscopic colour image.

    Parameters
    ----------
    image : (H, W, 3) uint8 array_like
        Colour image (RGB or BGR: the chroma is symmetric in the channels).
    root_uv : (2,) array_like, optional
        Pixel where the arm enters the view; the component nearest to it is kept.
    threshold : float, optional
        Chroma threshold; Otsu's, clipped to ``band``, when None.
    band : (float, float)
        Allowed range of the automatic threshold.
    kernel_px : int
        Size of the morphological kernel.
    min_area : int
        Components smaller than this are ignored.

    Returns
    -------
    mask : (H, W) bool ndarray
        Empty when no component is found.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be an (H, W, 3) uint8 array, got {img.shape} {img.dtype}")
    c = chroma(cv2.GaussianBlur(img, (5, 5), 0))
    if threshold is None:
        threshold = float(np.clip(_otsu(c[::2, ::2]), *band))
    grey = (c < threshold).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel_px, kernel_px))
    grey = cv2.morphologyEx(grey, cv2.MORPH_OPEN, k)
    grey = cv2.morphologyEx(grey, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grey, connectivity=8)
    H, W = grey.shape
    out = np.zeros((H, W), bool)
    big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    if not big:
        return out
    if root_uv is not None:
        ru, rv = float(root_uv[0]), float(root_uv[1])
        best, best_d = big[0], np.inf
        for i in big:
            ys, xs = np.nonzero(labels == i)
            d = float(np.min((xs - ru) ** 2 + (ys - rv) ** 2))
            if d < best_d - 1e-9 or (abs(d - best_d) < 1e-9 and stats[i, 4] > stats[best, 4]):
                best, best_d = i, d
        k_best = best
    else:
        border = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
        counts = np.bincount(border, minlength=n)
        k_best = max(big, key=lambda i: (counts[i], stats[i, cv2.CC_STAT_AREA]))
    comp = (labels == k_best).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(comp, contours, -1, 1, thickness=-1)
    return comp > 0


def iou(a, b) -> float:
    """Intersection over union of two binary masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
