"""Colour primitives of the segmenter: chroma, Otsu's threshold and the IoU of two masks."""

from __future__ import annotations

import numpy as np

__all__ = ["chroma", "iou", "otsu_threshold"]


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


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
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


def iou(a, b) -> float:
    """Intersection over union of two binary masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
