"""The endoscope segmenter: grey specular metal against red tissue, under bad light and water.

One frame goes through five steps, every size taken from the scene and the image:

1. **Colour model** on a small copy of the image (about 64 px wide): chromaticity
   ``(r, g) = (R, G) / (R + G + B)`` does not change with exposure, so bright and dark frames look
   alike in it. An Otsu split of the redness ``(R - B) / (R + G + B)`` (or the previous frame's
   model, for a video) labels the pixels; with a scene the split is at most half way from the
   entry's redness to the tissue's (Otsu cuts the tissue in two shades when the arm is small);
   two rounds of a linear discriminant on ``(r, g)`` (Fisher's LDA towards the entry disc's mean
   colour, the threshold where the two classes are equally many sigma away) refine it. A frame
   whose two classes do not separate has no arm; a small arm gets a second try on a copy twice
   as fine.
2. **Per-pixel score** (on a half-size copy where the thinnest part keeps 3 px of radius; the
   boundary is refined at full resolution at the end): the discriminant ``w . (r, g) - c``
   times ``R + G + B`` is linear in RGB, so one ``cv2.transform`` and one blur give the
   per-pixel score; metal is where it is negative, and black (vignetted) pixels are never metal.
3. **Bright neutral pixels** (specular highlights, bubbles, the water veil) are set aside: they
   are grey like the metal but much brighter than the metal's median level, scaled by the light
   where they lie (the tissue's smoothed brightness there over where the level was taken: the
   vignetted border is darker than the middle of the view). A pixel brighter
   than any blend of metal and tissue can be (the 90th percentile of either class's brightness)
   is metal only if it is clearly grey: the pinkish fringe of a veil over tissue is not.
4. **The arm** is the component of the metal pixels where the arm enters the image
   (:func:`~poseflex_classic.flex.segment.arm_entry`), after an opening that cuts bubble rims
   and thin bridges.
5. **Highlights and bubbles over the arm** come back: each set-aside component whose rim lies
   mostly on clearly metal arm pixels is the arm showing through, and one touching the arm
   whose rim lies mostly on clearly metal pixels of the arm and other big metal pieces joins
   those pieces (a bubble cutting the arm in two); holes are filled. A veil lying mostly on
   tissue (or on its own fringe) stays out. A piece of the arm farther than half the thinnest
   radius from its clearly metal pixels that hangs off it (a veil over the tissue beside the
   arm, as grey as the metal but not clearly so) is cut; one joining two big pieces of the arm
   (the arm under the veil) stays.

Rotational blur: the score is linear in the colours, so a blurred edge crosses the boundary
threshold where the arm covers about half the pixel, as the blurred mask does, if the metal
there is as bright as where the arm enters. A darker part (the shaded, farther tip) would need
more than half a pixel, and its smeared edge would come out too thin; so the full-resolution
boundary also takes a pixel that scores below half way between the most metal-like arm pixel
and the mean tissue within the thinnest radius around it (no brighter than either: a veil's
fringe is).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ._chroma import otsu_threshold
from ._entry import ArmEntry, arm_entry

__all__ = ["ArmSegmenter", "ColourModel", "prior_band_px", "segment_arm", "segment_image"]

_SMALL_WIDTH = 64  # px: the colour model's copy of the image (at least)
_MIN_FISHER = 2.0  # squared class separation over summed variances: below it, no arm
_BRIGHT = 1.6  # set aside grey pixels brighter than this times the metal's median level
_MAX_METAL_RED = 0.4  # the metal's redness (R - B) / (R + G + B) is below this share of the tissue's
_LIMB_PERCENTILE = 10.0  # the metal's brightness at its silhouette: this percentile of its pixels
_CLASS_SHARE = 0.22  # a pixel is metal within this share of the way from the metal to the tissue
_SIGMAS = 4.0  # ... or within this many of the metal's robust sigma
_CLASS_CAP = 0.5  # ... but never more than this share of the way
_CORE_SHARE = 0.5  # clearly metal: within this share of the labelling threshold's way from the metal
_MIX_PERCENTILE = 90.0  # a blend of metal and tissue is no brighter than this percentile of either
_MIX_MARGIN = 1.1  # ... times
_CORE_REACH = 0.5  # arm pixels this many thinnest radii from clearly metal ones may hang off it
_PRIOR_BRIGHT = 1.25  # away from a predicted mask, grey pixels brighter than this times the metal's level are out


@dataclass(frozen=True)
class ColourModel:
    """A linear discriminant on chromaticity: tissue where ``w . (r, g) > c``.

    Attributes
    ----------
    w : (2,) ndarray
        Direction from metal to tissue in ``(r, g)``.
    c : float
        Threshold that labels a pixel metal: four robust sigma of the metal's own spread
        (at most half way to the tissue).
    c_edge : float
        Threshold on the arm's boundary: where a pixel half metal, half tissue lies.
    metal_level : float
        Median brightness ``(R + G + B) / 3`` of the metal (8-bit levels).
    separation : float
        Fisher's ratio of the two classes (squared distance of the means over the summed
        variances, along ``w``).
    """

    w: np.ndarray
    c: float
    c_edge: float
    metal_level: float
    separation: float
    w_mean: np.ndarray | None = None
    c_mean: float = 0.0
    c_core: float | None = None
    mix_top: float = 255.0
    level_at_entry: bool = False

    def rgb_coefficients(self) -> np.ndarray:
        """``(4, 3)`` weights of R, G, B: the scores (labelling, boundary, beyond the metal, clearly
        metal) times ``R + G + B``.

        The third score is along the line from the metal's mean to the tissue's (no covariance),
        negative on the far side of the metal's median from the tissue: a tint the discriminant
        never saw (a greenish veil over the arm) is no closer to the tissue for it.
        """
        w = np.stack([self.w, self.w, self.w if self.w_mean is None else self.w_mean, self.w])
        c_core = self.c if self.c_core is None else self.c_core
        c = np.array([[self.c], [self.c_edge], [self.c if self.w_mean is None else self.c_mean], [c_core]])
        return np.hstack([w - c, -c]).astype(np.float32)


@dataclass(frozen=True, eq=False)
class Segmentation:
    """A segmented frame: ``mask`` (H, W) bool, the ``model`` used (None when no arm), ``reason``;
    ``unsure`` (H, W) bool when asked for (:func:`segment_image` ``unsure=True``), else None."""

    mask: np.ndarray
    model: ColourModel | None
    reason: str = ""
    unsure: np.ndarray | None = None


def _odd(x: float) -> int:
    k = max(round(x), 1)
    return k + 1 - k % 2


def _spread(x):
    """Median and robust sigma (1.4826 MAD) of ``x``."""
    m = float(np.median(x))
    return m, 1.4826 * float(np.median(np.abs(x - m))) + 1e-9


def _cov2(x):
    d = x - x.mean(0)
    return (d.T @ d) / max(len(x) - 1, 1) + 1e-7 * np.eye(2)


def _fit_model(rgb, rg, intensity, metal, core=None) -> ColourModel | None:
    """LDA direction from the two labelled classes; thresholds from the classes' robust spreads."""
    if metal.sum() < 20 or (~metal).sum() < 20:
        return None
    # the metal's colour from where the arm enters (a few pixels are enough for a chromaticity) ...
    cref = metal if core is None or core.sum() < 8 else core
    a, t = rg[metal], rg[~metal]
    w = np.linalg.solve(0.5 * (_cov2(a) + _cov2(t)), t.mean(0) - rg[cref].mean(0))
    # ... its brightness only from more of them (the entry may be darker than the rest of the arm)
    ref = metal if core is None or core.sum() < 20 else core
    pa, sa = _spread(rg[cref] @ w)
    pt, st = _spread(t @ w)
    c_class = pa + min(max(_SIGMAS * sa, _CLASS_SHARE * (pt - pa)), _CLASS_CAP * (pt - pa))
    # where a pixel half metal, half tissue falls: the score times R + G + B is linear in RGB
    # with the metal as dark as its silhouette's limb (its darker pixels), the tissue as it is
    ca_rgb, ct_rgb = rgb[ref].mean(0), rgb[~metal].mean(0)
    ca_rgb = ca_rgb * (np.percentile(intensity[ref], _LIMB_PERCENTILE) / max(float(intensity[ref].mean()), 1e-6))
    c_edge = float(w @ (ca_rgb[:2] + ct_rgb[:2])) / float(ca_rgb.sum() + ct_rgb.sum())
    c_edge = float(np.clip(c_edge, c_class, pa + 0.85 * (pt - pa)))
    fisher = (pt - pa) ** 2 / (sa * sa + st * st)
    w_mean = t.mean(0) - a.mean(0)
    c_mean = float(np.median(rg[cref] @ w_mean))
    # the metal's level: where the arm enters, its median; without a scene, a low percentile of
    # every grey pixel, since water and bubbles there are grey too, and brighter
    level = float(np.median(intensity[ref]) if core is not None and ref is core else np.percentile(intensity[ref], 25))
    c_core = pa + _CORE_SHARE * (c_class - pa)
    return ColourModel(
        w=w,
        c=c_class,
        c_edge=c_edge,
        metal_level=level,
        separation=fisher,
        w_mean=w_mean,
        c_mean=c_mean,
        c_core=c_core,
        mix_top=float(
            max(np.percentile(intensity[ref], _MIX_PERCENTILE), np.percentile(intensity[~metal], _MIX_PERCENTILE))
        ),
        level_at_entry=core is not None and ref is core,
    )


def _small_copy(image, k):
    """The image shrunk by ``k`` (area average), float32."""
    H, W = image.shape[:2]
    return cv2.resize(image, (W // k, H // k), interpolation=cv2.INTER_AREA).astype(np.float32)


def _colour_model(image, prior: ColourModel | None, entry_small, prior_mask=None, k=None, small=None):
    H, W = image.shape[:2]
    k = max(1, W // _SMALL_WIDTH) if k is None else k
    small = _small_copy(image, k) if small is None else small
    ws = small.shape[1]
    small = small.reshape(-1, 3)
    seeds = None
    if prior_mask is not None:  # the predicted arm's inside and the tissue clear of it
        share = cv2.resize(prior_mask.view(np.uint8) * np.float32(1.0), (W // k, H // k), interpolation=cv2.INTER_AREA)
        ring = np.ones((3, 3), np.uint8)
        inner = cv2.erode((share > 0.99).view(np.uint8), ring).reshape(-1).view(bool)
        outer = cv2.dilate((share > 0.0).view(np.uint8), ring).reshape(-1).view(bool)
        if inner.sum() >= 20 and (~outer).sum() >= 20:
            seeds = (inner, ~outer)
    total = small.sum(1) + 3.0
    intensity = total / 3.0
    floor = max(3.0, 0.03 * float(np.percentile(intensity, 99)))
    valid = intensity > floor
    if valid.sum() < 50:
        return None
    rgb, total, intensity = small[valid], total[valid], intensity[valid]
    rg = rgb[:, :2] / total[:, None]
    core = None
    if entry_small is not None:  # where the arm enters: metal, if it shows there
        (u, v), rad = entry_small
        ys, xs = np.divmod(np.nonzero(valid)[0], ws)
        core = (xs - u) ** 2 + (ys - v) ** 2 <= rad * rad
    if seeds is not None:
        inner, outer = seeds[0][valid], seeds[1][valid]
        first = _fit_model(rgb[inner | outer], rg[inner | outer], intensity[inner | outer], inner[inner | outer])
        metal = rg @ first.w < first.c if first is not None else inner
    elif prior is not None:
        metal = rg @ prior.w < prior.c
    else:
        red = (rgb[:, 0] - rgb[:, 2]) / total
        split = 2.0 * otsu_threshold(0.5 * (red + 1.0)) - 1.0
        if core is not None and core.sum() >= 5:
            # a small arm: Otsu's split may cut the tissue in two shades instead; at most half
            # way from the entry's redness (the metal, if it shows there) to the tissue's
            red_core = float(np.median(red[core]))
            if red_core < split:
                split = min(split, 0.5 * (red_core + float(np.median(red[red >= split]))))
        metal = red < split
    if seeds is not None:
        core = seeds[0][valid] if core is None else core | seeds[0][valid]
    model = None
    for _ in range(2):
        m = _fit_model(rgb, rg, intensity, metal, None if core is None else core & metal)
        if m is None:
            break
        model = m
        metal = rg @ m.w < m.c
    if model is None or model.separation < _MIN_FISHER:
        return None
    red = (rgb[:, 0] - rgb[:, 2]) / total
    if metal.sum() < 20 or (~metal).sum() < 20:
        return None
    if np.percentile(red[metal], 25) > _MAX_METAL_RED * max(float(np.median(red[~metal])), 1e-6):
        return None  # two shades of tissue, no grey metal
    return model


def _pick_component(labels, stats, n, entry: ArmEntry | None, root_uv, min_area, aside=None):
    big = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    if not big:
        return 0
    if entry is not None or root_uv is not None:
        uv = entry.uv_px if entry is not None else np.asarray(root_uv, float)
        H, W = labels.shape
        reach = max(entry.radius_px if entry is not None else 0.0, 2.0)
        # the biggest share of the disc of the arm's radius around the entry ...
        u0, u1 = int(max(uv[0] - reach, 0)), int(min(uv[0] + reach + 1, W))
        v0, v1 = int(max(uv[1] - reach, 0)), int(min(uv[1] + reach + 1, H))
        yy, xx = np.ogrid[v0:v1, u0:u1]
        disc = (xx - uv[0]) ** 2 + (yy - uv[1]) ** 2 <= reach * reach
        inside = np.bincount(labels[v0:v1, u0:u1][disc], minlength=n)
        inside[0] = 0
        ok = np.zeros(n, bool)
        ok[big] = True
        inside[~ok] = 0
        if inside.max() > 0:
            return int(np.argmax(inside))
        # ... or else the component nearest to it (on every other pixel)
        sub = labels[::2, ::2]
        ys, xs = np.nonzero(np.isin(sub, big))
        if ys.size == 0:
            return 0
        d = (2 * xs - uv[0]) ** 2 + (2 * ys - uv[1]) ** 2
        return int(sub[ys[np.argmin(d)], xs[np.argmin(d)]])
    border = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    counts = np.bincount(border, minlength=n).astype(float)
    if aside is not None and aside.any():  # water: a grey fringe around bright veil, not metal
        integral = cv2.integral(aside.view(np.uint8))
        for i in big:
            x, y, w, h = (int(v) for v in stats[i, :4])
            inside = integral[y + h, x + w] - integral[y, x + w] - integral[y + h, x] + integral[y, x]
            counts[i] *= (1.0 - inside / max(w * h, 1)) ** 2
    return max(big, key=lambda i: (counts[i], stats[i, cv2.CC_STAT_AREA]))


def segment_image(
    image,
    scene=None,
    *,
    root_uv=None,
    prior=None,
    model: ColourModel | None = None,
    entry: ArmEntry | None = None,
    unsure: bool = False,
    _guess: bool = True,
) -> Segmentation:
    """Segment the arm in one colour image; the mask, the colour model and a reason if empty.

    Parameters
    ----------
    image : (H, W, 3) uint8 array_like
        RGB (the redness and chromaticity are computed on channels 0 and 2 as red and blue).
    scene : Scene, optional
        Gives where the arm enters the image and its thickness (:func:`arm_entry`); without it
        the component with most pixels on the image border (or nearest to ``root_uv``) is the arm
        and sizes follow the image width.
    root_uv : (2,) array_like, optional
        Without a scene: a pixel where the arm enters the view.
    prior : (H, W) bool array_like, optional
        The arm's mask predicted for this frame (a tracker's render of its predicted pose). A
        soft prior: its inside and the tissue clear of it seed the colour model; inside it the
        half-coverage boundary test and grey pixels brighter than the metal (highlights,
        bubbles, veil over the arm) count as arm; pieces of metal lying mostly within
        :func:`prior_band_px` of it are kept even when a bubble cuts them off the arm; beyond
        that band a grey pixel must be no brighter than about the metal to join. Clear image
        evidence wins either way: red tissue inside the prediction stays out, metal connected
        to the arm outside it stays in. An empty prior is no prior. A :class:`ColourModel`
        passed here is taken as ``model``.
    model : ColourModel, optional
        A model from an earlier frame of the same video: it labels the pixels the model is
        refitted on, in place of the Otsu split.
    entry : ArmEntry, optional
        Precomputed ``arm_entry(scene)``.
    unsure : bool
        Also return the pixels the segmenter could not decide (``Segmentation.unsure``): the
        mask's pixels that are metal-coloured but not clearly so (a veil over the tissue
        beside the arm is such), and the bright grey pixels set aside (veil, bubbles,
        highlights) within the arm's thinnest radius of the mask (the arm may go on under
        them). A fit could leave these pixels out of its residual. On water frames (random
        scenes 1000-1007, 64 G3 frames) it covered half the pixels wrongly taken for the arm
        (24-95 % a frame) and 3 % of the right ones; 9 % under blur (the smeared edge).

    Returns
    -------
    Segmentation
        ``reason`` is ``"no-arm"`` when the frame shows no metal against tissue.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be an (H, W, 3) uint8 array, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    if isinstance(prior, ColourModel):
        prior, model = None, prior
    if prior is not None:
        prior = np.asarray(prior)
        if prior.shape != (H, W):
            raise ValueError(f"prior must be an (H, W) = {(H, W)} mask, got {prior.shape}")
        prior = prior.astype(bool, copy=False)
        if not prior.any():
            prior = None
    if entry is None and scene is not None:
        entry = arm_entry(scene)
    scale = W / 640.0
    if entry is not None:
        radius, far = entry.radius_px, entry.far_radius_px
    else:
        radius, far = 100.0 * scale, 10.0 * scale
    empty = np.zeros((H, W), bool)
    carried = model
    k0 = max(1, W // _SMALL_WIDTH)
    # a small arm may have too few pixels in the small copy: then once on a copy twice as fine
    for k in (k0, k0 // 2) if k0 >= 2 else (k0,):
        entry_small = None if entry is None else (entry.uv_px / k, max(0.7 * radius / k, 2.0))
        small = _small_copy(img, k)
        model = _colour_model(img, carried, entry_small, prior, k=k, small=small)
        if model is None and prior is not None:
            model = _colour_model(img, carried, entry_small, k=k, small=small)
        if model is not None:
            break
    if model is None:
        return Segmentation(empty, None, "no-arm")
    sigma = max(0.8, 0.08 * far, scale)
    # work on a half-size copy where the thinnest part keeps 3 px of radius (speed); the
    # boundary is then refined at full resolution
    f = 2 if far >= 6.0 else 1
    if f > 1:
        work = cv2.resize(img, (W // f, H // f), interpolation=cv2.INTER_AREA)
        blurred = cv2.GaussianBlur(work, (0, 0), max(np.sqrt(max((sigma / f) ** 2 - 0.25, 0.0)), 0.5))
        ent = None if entry is None else ArmEntry(entry.uv_px / f, entry.radius_px / f, entry.far_radius_px / f)
        ruv = None if root_uv is None else np.asarray(root_uv, float) / f
        pri = (
            None
            if prior is None
            else cv2.resize(prior.view(np.uint8), (W // f, H // f), interpolation=cv2.INTER_NEAREST).view(bool)
        )
    else:
        blurred = cv2.GaussianBlur(img, (0, 0), sigma)
        ent, ruv, pri = entry, root_uv, prior
    if ent is not None and not model.level_at_entry:
        model = _level_at_entry(blurred, model, ent)
    light = _light_ratio(small, model, entry_small, blurred.shape[:2])
    doubt = [] if unsure else None
    out = _segment_work(
        blurred, model, ent, ruv, pri, far / f, sigma / f, prior_band_px(entry, W) / f, light, refine=f > 1, doubt=doubt
    )
    if out is not None:
        out, mid = out
    if out is None:
        return Segmentation(empty, model, "no-arm")
    if entry is None and root_uv is None and _guess:
        guessed = _entry_from_border(out)
        if guessed is not None:  # once more, as if the scene had said where the arm enters
            guessed = ArmEntry(guessed.uv_px * f, guessed.radius_px * f, guessed.far_radius_px * f)
            return segment_image(img, entry=guessed, prior=prior, model=carried, unsure=unsure, _guess=False)
    unsure_px = None
    if doubt:
        unsure_px = doubt[0] if f == 1 else cv2.resize(doubt[0].view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
        unsure_px = unsure_px.view(bool)
    if f == 1:
        return Segmentation(out, model, "", unsure_px)
    # full resolution: the half-coverage boundary test on the pixels near the half-size boundary
    up = cv2.resize(out.view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
    box = np.ones((2 * f + 1, 2 * f + 1), np.uint8)
    inner = cv2.erode(up, box)
    band = cv2.dilate(up, box) > inner
    x0, y0, bw, bh = cv2.boundingRect(band.view(np.uint8))
    pad = int(np.ceil(3 * sigma))
    u0, v0, u1, v1 = max(x0 - pad, 0), max(y0 - pad, 0), min(x0 + bw + pad, W), min(y0 + bh + pad, H)
    ys, xs = np.nonzero(band[v0:v1, u0:u1])
    full = cv2.GaussianBlur(img[v0:v1, u0:u1], (0, 0), sigma)
    rgb = full[ys, xs].astype(np.float32)
    ys, xs = ys + v0, xs + u0
    coef = model.rgb_coefficients()
    ok = ((rgb @ coef[1]) < 0) | ((rgb @ coef[2]) < 0)
    if mid is not None:
        ok |= (rgb @ coef[0]) < mid[np.minimum(ys // f, mid.shape[0] - 1), np.minimum(xs // f, mid.shape[1] - 1)]
    ok &= rgb.sum(1) > 3.0 * _lit_floor(cv2.cvtColor(blurred, cv2.COLOR_RGB2GRAY))
    mask = inner.view(bool)
    mask[ys[ok], xs[ok]] = True
    return Segmentation(mask, model, "", unsure_px)


def _level_at_entry(blurred, model, entry: ArmEntry) -> ColourModel:
    """The metal's level where the arm enters, on the (half-size) work image, when the colour copy
    had too few metal pixels there (the arm enters at a corner, or is thin): all the metal's
    pixels would mix in a veil or bubbles as grey as the metal and brighter."""
    H, W = blurred.shape[:2]
    (u, v), rad = entry.uv_px, max(0.7 * entry.radius_px, 2.0)
    u0, u1 = int(max(u - rad, 0)), int(min(u + rad + 1, W))
    v0, v1 = int(max(v - rad, 0)), int(min(v + rad + 1, H))
    if u1 <= u0 or v1 <= v0:
        return model
    yy, xx = np.ogrid[v0:v1, u0:u1]
    disc = (xx - u) ** 2 + (yy - v) ** 2 <= rad * rad
    patch = blurred[v0:v1, u0:u1].astype(np.float32)
    grey = patch.sum(2) / 3.0
    score = cv2.transform(patch, model.rgb_coefficients()[:1]).reshape(grey.shape)
    metal = (score < 0) & disc & (grey > _lit_floor(blurred.mean(2)))
    if metal.sum() < 20:
        return model
    return replace(model, metal_level=float(np.median(grey[metal])), level_at_entry=True)


def _lit_floor(grey) -> float:
    """Below this grey level a pixel is unlit (vignetting): never metal."""
    return max(3.0, 0.03 * float(np.percentile(grey[::2, ::2], 99)))


def _light_ratio(small, model, entry_small, shape):
    """The light at each pixel over the light where the metal's level was taken: the tissue's
    brightness smoothed over a tenth of the view (normalised convolution), on the small copy."""
    level = small.sum(2) / 3.0
    tissue = cv2.transform(small, model.rgb_coefficients()[:1]).reshape(level.shape) >= 0
    tissue &= level > max(3.0, 0.03 * float(np.percentile(level, 99)))
    s = 0.1 * small.shape[1]
    num = cv2.GaussianBlur(level * tissue, (0, 0), s)
    den = cv2.GaussianBlur(tissue.astype(np.float32), (0, 0), s)
    if not (den > 0.05).any():
        return None
    light = np.where(den > 0.05, num / np.maximum(den, 1e-6), np.nan)
    metal = ~tissue
    ref = metal
    if entry_small is not None:
        (u, v), rad = entry_small
        yy, xx = np.mgrid[: small.shape[0], : small.shape[1]]
        disc = (xx - u) ** 2 + (yy - v) ** 2 <= rad * rad
        if (metal & disc).sum() >= 20:
            ref = metal & disc
        elif model.level_at_entry and disc.any():
            ref = disc
    vals = light[ref & np.isfinite(light)]
    if vals.size == 0:
        return None
    ratio = np.nan_to_num(light / float(np.median(vals)), nan=1.0)
    ratio = np.clip(ratio, 0.33, 3.0).astype(np.float32)
    return cv2.resize(ratio, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _segment_work(blurred, model, entry, root_uv, prior, far, sigma, band, light=None, refine=False, doubt=None):
    """Steps 2-5 on the (possibly half-size) blurred image: None, or the arm's filled mask and
    (``refine``: for the boundary's refinement at full resolution) the local half-contrast
    threshold of :func:`_half_contrast`, None without one. ``doubt``: a list the undecided
    pixels (see ``segment_image(unsure=True)``) are appended to."""
    H, W = blurred.shape[:2]
    fb = blurred.astype(np.float32)
    raw = cv2.transform(fb, model.rgb_coefficients())
    scores = raw < 0
    grey = cv2.cvtColor(blurred, cv2.COLOR_RGB2GRAY)
    lit = grey > _lit_floor(grey)
    beyond = scores[..., 2]
    metal = (scores[..., 0] | beyond) & lit
    edge_metal = (scores[..., 1] | beyond) & lit
    strong = (scores[..., 3] | beyond) & lit
    if _MIX_MARGIN > 0:  # brighter than any blend of metal and tissue: only clearly grey pixels
        metal &= strong | (grey <= _MIX_MARGIN * model.mix_top)
    bright_level = _BRIGHT * model.metal_level
    aside = np.zeros((H, W), bool)
    if light is not None:
        aside = metal & (grey > bright_level * light)
        metal &= ~aside
    elif bright_level < 250:
        aside = metal & (grey > bright_level)
        metal &= ~aside
    near = None
    if prior is not None:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * round(band) + 1,) * 2)
        near = cv2.dilate(prior.view(np.uint8), disc).view(bool)
        # inside the prediction: the boundary test and bright grey (arm under bubbles and veil);
        # outside its band: grey no brighter than about the metal
        metal = metal | ((edge_metal | aside) & prior)
        metal &= near | (grey <= _PRIOR_BRIGHT * model.metal_level)
        aside &= ~prior
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (_odd(max(3.0, 0.35 * far)),) * 2)
    m8 = cv2.morphologyEx(metal.view(np.uint8), cv2.MORPH_OPEN, kern)
    min_area = max(5.0, 0.5 * np.pi * far * far)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    best = _pick_component(labels, stats, n, entry, root_uv, min_area, aside)
    keep = np.zeros(n, bool)
    keep[best] = best > 0
    if near is not None:  # pieces of metal mostly inside the prediction's band (cut off by bubbles)
        inside = np.bincount(labels[near], minlength=n)
        keep |= (inside >= 0.5 * stats[:, cv2.CC_STAT_AREA]) & (stats[:, cv2.CC_STAT_AREA] >= 0.25 * min_area)
        keep[0] = False
    if not keep.any():
        return None
    arm = keep[labels]
    if aside.any():
        arm = _shown_through(arm, aside, strong, labels, stats[:, cv2.CC_STAT_AREA] >= 0.25 * min_area)
    if prior is None:
        arm = _trim_hanging(arm, strong, aside, max(2.0 * sigma, _CORE_REACH * far), entry, root_uv, min_area)
    grow = int(np.ceil(2 * sigma))
    arm |= cv2.dilate(arm.view(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)).view(bool) & edge_metal
    mid = None
    if refine:
        mid = _half_contrast(
            np.ascontiguousarray(raw[..., 0]), grey, arm & ~aside, lit & ~aside & ~arm, max(2.0 * sigma, far)
        )
    contours, _ = cv2.findContours(arm.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros((H, W), np.uint8)
    cv2.drawContours(out, contours, -1, 1, thickness=-1)
    if doubt is not None:  # the caller asked for the pixels not decided
        reach = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * round(max(far, 1.0)) + 1,) * 2)
        near_arm = cv2.dilate(out, reach).view(bool)
        doubt.append((out.view(bool) & ~strong) | (aside & near_arm & ~out.view(bool)))
    return out.view(bool), mid


def _trim_hanging(arm, strong, aside, reach, entry, root_uv, min_area):
    """``arm`` without the metal-coloured pieces farther than ``reach`` from its clearly metal
    pixels that hang off it (a veil over the tissue beside the arm); such a piece joining two
    big pieces of the arm is the arm under a veil, and stays. Set-aside pixels taken into the
    arm (bubbles on it) are never cut."""
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * round(reach) + 1,) * 2)
    zone = cv2.dilate((arm & strong).view(np.uint8), disc).view(bool)
    trimmed = arm & (zone | aside)
    cut = arm & ~trimmed
    if not trimmed.any() or not cut.any():
        return arm
    n2, lab2, st2, _ = cv2.connectedComponentsWithStats(trimmed.view(np.uint8), connectivity=8)
    n3, lab3 = cv2.connectedComponents(cut.view(np.uint8), connectivity=8)
    grown = cv2.dilate(lab3.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int64)
    ring = (grown > 0) & trimmed
    pairs = np.unique(grown[ring] * n2 + lab2[ring])  # (cut piece, arm piece) side by side
    pc, pl = np.divmod(pairs, n2)
    big = st2[:, cv2.CC_STAT_AREA] >= 0.25 * min_area
    sel = big[pl] & (pl > 0)
    bridge = np.bincount(pc[sel], minlength=n3) >= 2
    bridge[0] = False
    kept = trimmed | bridge[lab3]
    n2, lab2, st2, _ = cv2.connectedComponentsWithStats(kept.view(np.uint8), connectivity=8)
    best = _pick_component(lab2, st2, n2, entry, root_uv, min_area, None)
    return lab2 == best if best > 0 else arm


def _half_contrast(score, grey, arm, ok, radius):
    """Where a pixel is half the local metal, half the local tissue: the mean of the most
    metal-like score of the arm within ``radius`` and the tissue's mean score there (``ok``
    pixels of positive score clear of the arm); ``-inf``-like where either is missing or the
    pixel is brighter than both (a blend is not: a veil's fringe is).

    The score is linear in RGB, so a pixel the arm covers by half scores half way between
    the metal and the tissue beside it; the global boundary threshold assumes the metal's
    brightness where the arm enters, and a darker (farther, shaded) part of the arm then needs
    more than half a pixel to pass it, so its blurred edge comes out too thin."""
    H, W = score.shape
    r = int(np.ceil(radius))
    big = np.float32(1e9)
    out = np.full((H, W), -big, np.float32)
    x, y, w, h = cv2.boundingRect(arm.view(np.uint8))
    if w == 0:
        return None
    u0, v0, u1, v1 = max(x - 2 * r, 0), max(y - 2 * r, 0), min(x + w + 2 * r, W), min(y + h + 2 * r, H)
    s, a = score[v0:v1, u0:u1], arm[v0:v1, u0:u1]
    g = grey[v0:v1, u0:u1]
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    metal_s = s.copy()
    metal_s[~a] = big
    metal_min = cv2.erode(metal_s, k)
    clear = ok[v0:v1, u0:u1] & ~cv2.dilate(a.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool) & (s > 0)
    cf = clear.astype(np.float32)
    ksz = (2 * r + 1, 2 * r + 1)
    den = cv2.boxFilter(cf, -1, ksz, normalize=False)
    num = cv2.boxFilter(s * cf, -1, ksz, normalize=False)
    tissue_grey = cv2.boxFilter(g.astype(np.float32) * cf, -1, ksz, normalize=False)
    dn = np.maximum(den, 1.0)
    top = np.maximum(cv2.dilate(g * a.view(np.uint8), k).astype(np.float32), tissue_grey / dn)
    good = (metal_min < big) & (den >= 3) & (g <= _MIX_MARGIN * top)
    if not good.any():
        return None
    out[v0:v1, u0:u1] = np.where(good, 0.5 * (metal_min + num / dn), -big)
    return out


def prior_band_px(entry: ArmEntry | None, width: int) -> float:
    """How far (px) from a predicted mask its soft prior reaches: the prediction's allowed error.

    Half the thinnest radius the scene expects (``entry.far_radius_px``), at least 2 px per
    640 px of image width; without a scene, 5 px per 640.
    """
    scale = width / 640.0
    if entry is None:
        return 5.0 * scale
    return max(2.0 * scale, 0.5 * entry.far_radius_px)


def _entry_from_border(arm) -> ArmEntry | None:
    """Without a scene: where ``arm`` meets the image border, and half that stretch as its radius.

    The far radius (the thinnest part) is taken as a tenth of it, the default scene's ratio.
    """
    H, W = arm.shape
    sides = [
        (arm[0, :], lambda t: (t, 0.0)),
        (arm[-1, :], lambda t: (t, H - 1.0)),
        (arm[:, 0], lambda t: (0.0, t)),
        (arm[:, -1], lambda t: (W - 1.0, t)),
    ]
    side, to_uv = max(sides, key=lambda st: int(st[0].sum()))
    idx = np.nonzero(side)[0]
    if idx.size < 3:
        return None
    radius = 0.5 * float(idx.size)
    uv = np.array(to_uv(float(np.median(idx))), float)
    return ArmEntry(uv_px=uv, radius_px=radius, far_radius_px=max(0.1 * radius, 2.0))


def _shown_through(arm, aside, strong, pieces=None, big=None) -> np.ndarray:
    """``arm`` with the set-aside components whose one-pixel rim (image border left out) lies
    mostly on clearly metal pixels of the arm: highlights and bubbles on the arm, not water
    beside it. With ``pieces`` (the metal's component labels) and ``big`` (which of them are big
    enough), a bubble that touches the arm and whose rim lies mostly on clearly metal pixels of
    the arm and of big pieces joins those pieces to the arm (a bubble cutting the arm in two)."""
    n, lab = cv2.connectedComponents(aside.view(np.uint8), connectivity=4)
    if n <= 1:
        return arm
    lab16 = lab.astype(np.uint16) if n < 65535 else lab.astype(np.float32)
    grown = cv2.dilate(lab16, np.ones((3, 3), np.uint8))
    ring = (grown > 0) & ~aside
    ring[0, :] = ring[-1, :] = ring[:, 0] = ring[:, -1] = False
    ids = grown[ring].astype(np.int64)
    total = np.maximum(np.bincount(ids, minlength=n), 1)
    on_strong = strong[ring]
    arm = arm.copy()
    for _ in range(1 if pieces is None else 3):
        on_arm = np.bincount(ids, weights=arm[ring] & on_strong, minlength=n)
        keep = on_arm > 0.5 * total
        if pieces is not None:
            pid = pieces[ring]
            ok = big[pid] & (pid > 0) & on_strong
            on_any = np.bincount(ids, weights=(arm[ring] & on_strong) | ok, minlength=n)
            link = (on_arm > 0) & (on_any > 0.5 * total) & ~keep
            link[0] = False
            if link.any():
                sel = link[ids] & ok
                add = np.zeros(big.size, bool)
                add[pid[sel]] = True
                arm |= add[pieces]
                keep |= link
        keep[0] = False
        before = int(arm.sum())
        arm |= keep[lab]
        if pieces is None or int(arm.sum()) == before:
            break
    return arm


def segment_arm(image, scene=None, *, root_uv=None, prior=None, model: ColourModel | None = None) -> np.ndarray:
    """Binary mask of the grey arm in an endoscopic colour image (see :func:`segment_image`).

    Parameters
    ----------
    image : (H, W, 3) uint8 array_like
        RGB.
    scene : Scene, optional
        Where the arm enters and how thick it is; without it, the border component is the arm.
    root_uv : (2,) array_like, optional
        Without a scene: a pixel where the arm enters the view.
    prior : (H, W) bool array_like, optional
        The mask predicted for this frame, a soft prior (see :func:`segment_image`).
    model : ColourModel, optional
        An earlier frame's colour model (a video).

    Returns
    -------
    mask : (H, W) bool ndarray
        Empty when no arm is found.
    """
    return segment_image(image, scene, root_uv=root_uv, prior=prior, model=model).mask


class ArmSegmenter:
    """Segments the frames of one video with a colour model carried from frame to frame.

    The state is the last good :class:`ColourModel`; it labels the next frame's pixels (so a
    frame where Otsu's split would go wrong, a veil over half the view, starts from the
    video's colours) and is refitted on each frame, so slow changes of light follow.

    Parameters
    ----------
    scene : Scene, optional

    Examples
    --------
    >>> from poseflex_classic.flex.model.scene import default_scene
    >>> seg = ArmSegmenter(default_scene())
    >>> seg(np.zeros((480, 640, 3), np.uint8)).reason
    'no-arm'
    """

    def __init__(self, scene=None) -> None:
        self.scene = scene
        self.entry = arm_entry(scene) if scene is not None else None
        self.model: ColourModel | None = None

    def __call__(self, image, prior=None) -> Segmentation:
        """Segment the next frame; ``prior``: its predicted (H, W) bool mask, a soft prior."""
        res = segment_image(image, self.scene, prior=prior, model=self.model, entry=self.entry)
        if res.model is None and self.model is not None:  # the carried model may have misled: start afresh
            res = segment_image(image, self.scene, prior=prior, entry=self.entry)
        if res.model is not None and res.mask.any():
            self.model = res.model
        return res

    def reset(self) -> None:
        """Forget the colour model (a new video)."""
        self.model = None
