"""The endoscope segmenter under the paper's Table-4 conditions, and the renderer's varied looks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.segment import ArmSegmenter, arm_entry, iou, segment_arm, segment_image
from poseflex_classic.flex.sim.corrupt import corrupt_frame
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.render import DEFAULT_LOOK, draw_look, render_frame

SCENE = default_scene()
POSES = ([0.6, 0.45, 0.1, 1.0], [0.9, -0.5, -0.2, 0.4], [0.3, 0.8, 0.25, -2.0])


@pytest.fixture(scope="module")
def frames():
    return [render_frame(SCENE, q, rng=40 + i, supersample=2) for i, q in enumerate(POSES)]


@pytest.mark.parametrize("kind", [None, "bright", "dark", "occlusion", "blur"])
def test_iou_under_each_condition(frames, kind):
    # the exact mask (the blurred mask under blur; the whole arm under water and bubbles, which
    # it shows through); the boundary is within about a pixel, so IoU well above 0.9 where the
    # colours separate; a washed-out tissue centre (bright) or a veil beside the arm (occlusion)
    # costs one of these three frames up to a quarter
    floor = 0.85 if kind in ("bright", "occlusion") else 0.95
    got = []
    for i, f in enumerate(frames):
        img, mask = (f.image, f.mask) if kind is None else corrupt_frame(f, [(kind, 0.5)], rng=i, camera=SCENE.camera)
        truth = mask if kind == "blur" else f.mask
        got.append(iou(segment_arm(img, SCENE), truth))
    assert np.median(got) > floor, got


def test_scene_free_fallback_finds_the_border_arm(frames):
    for i, f in enumerate(frames):
        img, _ = corrupt_frame(f, [("dark", 0.5)], rng=i, camera=SCENE.camera)
        assert iou(segment_arm(img), f.mask) > 0.95


def test_no_arm_frames():
    rng = np.random.default_rng(1)
    red = np.zeros((480, 640, 3), np.uint8)
    red[..., 0] = rng.integers(150, 220, red.shape[:2])
    red[..., 1], red[..., 2] = 60, 50
    for img in (np.zeros((480, 640, 3), np.uint8), np.full((480, 640, 3), 128, np.uint8), red):
        res = segment_image(img, SCENE)
        assert res.reason == "no-arm" and not res.mask.any()


def test_arm_entry_is_on_the_straight_arm():
    for scene in (SCENE, random_scene(3)):
        e = arm_entry(scene)
        f = render_frame(scene, [0.0] * (scene.arm.n_segments + 2), rng=0, supersample=1)
        u, v = np.round(e.uv_px).astype(int)
        H, W = scene.camera.shape
        assert 0 <= u < W and 0 <= v < H
        win = f.mask[max(v - 3, 0) : v + 4, max(u - 3, 0) : u + 4]
        assert win.any()
        assert e.far_radius_px <= e.radius_px


def test_video_segmenter_carries_its_colour_model(frames):
    seg = ArmSegmenter(SCENE)
    first = seg(frames[0].image)
    assert seg.model is first.model is not None
    second = seg(frames[1].image)
    assert iou(second.mask, frames[1].mask) > 0.95
    seg(np.zeros((480, 640, 3), np.uint8))  # no arm: the model is kept
    assert seg.model is second.model
    seg.reset()
    assert seg.model is None


def test_bad_image_raises():
    with pytest.raises(ValueError, match="image"):
        segment_arm(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="image"):
        segment_image(np.zeros((10, 10, 3), np.float32))


def test_looks_vary_but_geometry_does_not():
    q = POSES[1]
    a = render_frame(SCENE, q, rng=5, supersample=2)
    b = render_frame(SCENE, q, rng=6, supersample=2)
    c = render_frame(SCENE, q, rng=5, supersample=2, look=DEFAULT_LOOK)
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.depth, b.depth) and np.array_equal(a.mask, c.mask)
    assert np.abs(a.image.astype(int) - b.image).mean() > 3.0
    looks = [draw_look(i) for i in range(50)]
    tissue = np.array([lk.tissue_rgb for lk in looks])
    metal = np.array([lk.metal_rgb for lk in looks])
    assert np.all(tissue[:, 0] > 1.4 * tissue[:, 2])  # reddish tissue
    assert np.all(np.ptp(metal, axis=1) < 0.15 * metal.mean(axis=1) + 0.05)  # greyish metal
    assert np.ptp(tissue[:, 1] / tissue[:, 0]) > 0.1 and np.ptp(metal.mean(axis=1)) > 0.2  # they vary


def test_prior_mask_helps_under_water_and_never_overrides_the_image(frames):
    from poseflex_classic.flex.sim.render import render_mask

    got, base = [], []
    for i, f in enumerate(frames):
        img, _ = corrupt_frame(f, [("occlusion", 0.5)], rng=i, camera=SCENE.camera)
        near = render_mask(SCENE, np.add(POSES[i], (0.05, -0.05, 0.03, 0.05)))  # a tracker's small miss
        got.append(iou(segment_arm(img, SCENE, prior=near), f.mask))
        base.append(iou(segment_arm(img, SCENE), f.mask))
        # a prior of another pose (IoU with the truth about 0.5) on a clean frame: the image wins
        wrong = render_mask(SCENE, POSES[(i + 1) % len(POSES)])
        assert iou(wrong, f.mask) < 0.7
        assert iou(segment_arm(f.image, SCENE, prior=wrong), f.mask) > 0.95
    assert np.median(got) >= np.median(base) - 0.01 and np.median(got) > 0.85, (got, base)
    seg = ArmSegmenter(SCENE)
    assert iou(seg(frames[0].image, prior=frames[0].mask).mask, frames[0].mask) > 0.95
    assert np.array_equal(
        segment_arm(frames[0].image, SCENE, prior=np.zeros((480, 640), bool)), segment_arm(frames[0].image, SCENE)
    )
    with pytest.raises(ValueError, match="prior"):
        segment_arm(frames[0].image, SCENE, prior=np.zeros((10, 10), bool))


# frames of random scenes where an earlier segmenter failed (IoU then -> now): a small arm under
# bright light whose 64-px colour copy split the tissue instead (0.00 -> 1.00); a small arm with
# too few pixels in that copy for a class (0.00 -> 0.99); the lit middle of an arm entering from
# a dark vignetted border set aside as water (blur 0.58 -> 0.97, dark 0.87 -> 1.00); bubbles
# cutting the arm in two (0.82 -> 0.99); a veil over the tissue hanging off the arm's side, as
# grey as the metal but not clearly so (0.84 -> 0.95)
@pytest.mark.parametrize(
    ("scene_seed", "corrupt", "seed", "n", "index", "floor"),
    [
        (3000, "bright:0.5", 501, 6, 1, 0.95),
        (3000, None, 500, 6, 3, 0.95),
        (6, "blur:0.5", 704, 4, 0, 0.9),
        (2, "dark:0.5", 302, 4, 1, 0.95),
        (5, "occlusion:0.5", 603, 4, 3, 0.92),
        (1005, "occlusion:0.5", 603, 4, 1, 0.92),
    ],
)
def test_random_scene_frames_that_once_failed(scene_seed, corrupt, seed, n, index, floor):
    from itertools import islice

    from poseflex_classic.flex.sim.simulate import simulate_frames

    scene = random_scene(scene_seed)
    f = next(islice(simulate_frames(scene, group="G3", n=n, seed=seed, corrupt=corrupt), index, None))
    truth = f.mask if corrupt and corrupt.startswith("blur") else f.clean_mask
    assert iou(segment_arm(f.image, scene), truth) > floor


def _two_tone_arm(smear):
    """Red tissue, a bright grey arm entering from the bottom and a thin darker grey part (the
    shaded, farther tip) going up, smeared sideways by ``smear`` px; and the half-coverage mask."""
    rng = np.random.default_rng(3)
    H, W = 480, 640
    cover = np.zeros((H, W), np.float32)
    cover[300:, 250:390] = 1.0  # bright proximal part at the entry
    cover[80:300, 305:335] = 1.0  # thin dark distal part
    dark = np.zeros((H, W), np.float32)
    dark[80:300, 305:335] = 1.0
    tissue = np.stack([rng.normal(170, 6, (H, W)), rng.normal(60, 4, (H, W)), rng.normal(55, 4, (H, W))], -1)
    metal = np.where(dark[..., None] > 0, 70.0, 150.0) * np.array([1.0, 1.02, 1.05])
    img = cover[..., None] * metal + (1 - cover[..., None]) * tissue
    k = np.ones((1, smear), np.float32) / smear
    img = cv2.filter2D(img.astype(np.float32), -1, k, borderType=cv2.BORDER_REFLECT)
    exact = cv2.filter2D(cover, -1, k, borderType=cv2.BORDER_REFLECT) >= 0.5
    return np.clip(np.round(img), 0, 255).astype(np.uint8), exact


def test_a_smeared_darker_tip_keeps_its_width():
    # the boundary threshold is half way between the local metal and tissue: a darker part of
    # the arm smeared by rotational blur is as wide as its half-coverage mask (before: one to
    # two pixels thinner on each side, from the brighter entry's global threshold)
    from poseflex_classic.flex.segment import ArmEntry

    img, exact = _two_tone_arm(9)
    entry = ArmEntry(uv_px=np.array([320.0, 479.0]), radius_px=70.0, far_radius_px=15.0)
    mask = segment_image(img, entry=entry).mask
    tip = np.zeros_like(exact)
    tip[100:280] = True
    missed = (exact & ~mask & tip).sum() / (2 * 180)  # px per row and side
    added = (mask & ~exact & tip).sum() / (2 * 180)
    assert missed < 0.5 and added < 0.5, (missed, added)


def test_unsure_pixels_are_the_undecided_ones():
    from poseflex_classic.flex.segment import ArmEntry

    img, exact = _two_tone_arm(1)
    entry = ArmEntry(uv_px=np.array([320.0, 479.0]), radius_px=70.0, far_radius_px=15.0)
    assert segment_image(img, entry=entry).unsure is None  # only when asked for
    clean = segment_image(img, entry=entry, unsure=True)
    assert clean.unsure.shape == exact.shape and clean.unsure[exact].mean() < 0.05
    veiled = img.copy()  # a bright grey blob (water, a bubble) against the arm's side
    cv2.circle(veiled, (345, 200), 12, (250, 250, 250), -1)
    res = segment_image(veiled, entry=entry, unsure=True)
    blob = np.zeros_like(exact)
    cv2.circle(blob.view(np.uint8), (345, 200), 10, 1, -1)
    assert res.unsure[blob & ~exact].mean() > 0.5 and not res.mask[blob & ~exact].all()
