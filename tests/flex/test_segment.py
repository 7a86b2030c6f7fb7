"""Tests of the classical colour segmenter against the renderer's ground-truth masks."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.segment import chroma, iou, segment_arm
from poseflex_classic.flex.sim.render import render_frame

SCENE = default_scene()


@pytest.fixture(scope="module")
def frame():
    return render_frame(SCENE, [0.6, 0.45, 0.1, -0.8], rng=3, supersample=2)


def test_segment_matches_rendered_mask(frame):
    # the boundary is anti-aliased and blurred by 5x5 smoothing: about one pixel of a
    # ~2000-pixel perimeter on an arm of ~40000 pixels, so IoU well above 0.95
    mask = segment_arm(frame.image)
    assert iou(mask, frame.mask) > 0.95


def test_segment_picks_component_nearest_root(frame):
    img = frame.image.copy()
    img[20:80, 20:120] = 128  # a grey patch away from the arm, bigger than the 200 px floor
    mask = segment_arm(img, root_uv=(320, 479))
    assert not mask[50, 60] and iou(mask, frame.mask) > 0.95


def test_segment_without_arm_is_empty_or_small():
    rng = np.random.default_rng(0)
    red = np.zeros((120, 160, 3), np.uint8)
    red[..., 0] = rng.integers(150, 220, red.shape[:2])
    red[..., 1] = 60
    red[..., 2] = 50
    assert segment_arm(red).sum() < 0.05 * red.shape[0] * red.shape[1]


def test_chroma_and_iou_and_bad_input():
    assert chroma(np.full((2, 2, 3), 90, np.uint8)).max() == 0.0
    a = np.zeros((4, 4), bool)
    a[:2] = True
    b = np.zeros((4, 4), bool)
    b[:, :2] = True
    assert iou(a, b) == pytest.approx(4 / 12)
    assert iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0
    with pytest.raises(ValueError, match="image"):
        segment_arm(np.zeros((10, 10), np.uint8))


def test_skeleton_estimator_uses_segmenter_without_mask(frame):
    from poseflex_classic.estimators import FlexFrame
    from poseflex_classic.flex.eval.metrics import flex_errors_deg
    from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator

    res = SkeletonEstimator(SCENE).estimate(FlexFrame("c", image=frame.image))
    # the exact mask of this pose gives "uncertain" too (the yaw is weakly determined)
    assert res.pose is not None and res.status in ("ok", "uncertain"), res.status
    e = flex_errors_deg([[0.6, 0.45, 0.1, -0.8]], [res.pose.as_array()])[0]
    assert np.all(e < [10.0, 10.0, 5.0, 8.0]), e


def test_otsu_is_scikit_images_split():
    """The hand-written Otsu picks scikit-image's split (where no two splits nearly tie) and
    returns the upper edge of its last background bin."""
    from skimage.filters import threshold_otsu

    from poseflex_classic.flex.segment import _otsu

    rng = np.random.default_rng(4)
    for _ in range(20):
        lo, hi = rng.uniform(0.02, 0.2), rng.uniform(0.4, 0.8)
        v = np.concatenate([rng.normal(lo, 0.03, 3000), rng.normal(hi, 0.05, 5000)]).clip(0, 1)
        hist, edges = np.histogram(v, bins=256, range=(0.0, 1.0))
        ref = float(threshold_otsu(hist=(hist, 0.5 * (edges[:-1] + edges[1:])))) + 0.5 / 256
        assert _otsu(v) == pytest.approx(ref, abs=1e-12)
        assert lo < _otsu(v) < hi
