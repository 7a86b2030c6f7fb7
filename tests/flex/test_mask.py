"""The one mask clean-up and the one signed-distance convention (outside > 0) of flex/mask.py."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from poseflex_classic.flex.mask import clean_mask, mask_signed_distance, touches_border


def test_border_component_keeps_the_arm_and_fills_holes():
    m = np.zeros((100, 100), bool)
    m[50:100, 40:60] = True
    m[70:75, 48:52] = False  # a hole
    m[5:30, 5:35] = True  # a bigger blob that does not touch the border
    out = clean_mask(m, keep="border-component")
    assert out[72, 50] and not out[10, 10] and touches_border(out)
    assert out.sum() == 50 * 20  # the arm, its hole filled, nothing else
    assert not clean_mask(np.zeros((10, 10)), keep="border-component").any()


def test_border_component_without_border_is_the_largest():
    m = np.zeros((60, 60), bool)
    m[10:20, 10:20] = True
    m[30:50, 30:45] = True
    out = clean_mask(m, keep="border-component")
    assert not touches_border(out) and out.sum() == 20 * 15 and out[40, 40]


def test_blobs_keeps_every_large_blob():
    m = np.zeros((80, 80), bool)
    m[10:30, 10:30] = True  # 400 px
    m[50:70, 50:70] = True  # 400 px
    m[5:7, 70:72] = True  # 4 px: dropped
    out = clean_mask(m)
    assert out[20, 20] and out[60, 60] and not out[6, 71]
    assert clean_mask(m, keep="border-component").sum() == 400  # one of the two


def test_clean_mask_rejects_unknown_rule():
    with pytest.raises(ValueError, match="keep"):
        clean_mask(np.zeros((5, 5)), keep="largest")


@pytest.mark.parametrize("precise", [True, False])
def test_signed_distance_is_positive_outside(precise):
    m = np.zeros((30, 40), bool)
    m[10:20, 10:30] = True
    d = mask_signed_distance(m, pad=0, border=0, precise=precise)
    assert d.dtype == np.float32 and d.shape == m.shape
    assert np.all(d[m] < 0) and np.all(d[~m] > 0)
    assert d[15, 9] == pytest.approx(0.5) and d[15, 10] == pytest.approx(-0.5)  # the edge at 9.5
    assert d[15, 0] == pytest.approx(9.5) and d[15, 15] == pytest.approx(-4.5)


def test_chamfer_distance_is_opencvs_on_the_whole_image():
    """``precise=False``: OpenCV's 5x5 chamfer inside and outside, on the replicated image."""
    rng = np.random.default_rng(3)
    for _ in range(30):
        m = cv2.GaussianBlur(rng.random((37, 41)), (0, 0), 2.0) > 0.5
        d = mask_signed_distance(m, pad=1, border=0, precise=False)
        p = cv2.copyMakeBorder(m.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_REPLICATE)
        din = cv2.distanceTransform(p, cv2.DIST_L2, 5)
        dout = cv2.distanceTransform(1 - p, cv2.DIST_L2, 5)
        np.testing.assert_array_equal(d, np.where(p > 0, 0.5 - din, dout - 0.5))
