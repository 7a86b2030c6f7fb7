"""Corruptions of rendered frames, and arm variants (the flexible-arm paper's robustness study).

Each corruption takes a :class:`~poseflex_classic.flex.sim.render.RenderedFrame`, a strength in [0, 1]
and an ``rng``, and returns the corrupted colour image and the mask an observer would get:

- ``bright``, ``dark``: over- and under-exposure (with the extra noise of a dark image);
- ``occlusion``: flushing water (a hazy veil) and bubbles; the arm is hidden under them;
- ``blur``: rotational motion blur of the scope about the optical centre;
- ``mask-noise``: jittered boundary, holes and spurious blobs in the mask.

Arm variants for the paper's Table 4: ``thick``/``thin`` (radius +-20 %), ``long``/``short``
(every length +-20 %), ``three-segment`` (one more bending segment).
"""

from __future__ import annotations

import cv2
import numpy as np

from ...errors import InputError
from ..model.arm import ArmConfig

__all__ = ["CORRUPTIONS", "VARIANTS", "corrupt_frame", "parse_corruptions", "vary_arm"]

CORRUPTIONS = ("bright", "dark", "occlusion", "blur", "mask-noise")
VARIANTS = ("thick", "thin", "long", "short", "three-segment")


def parse_corruptions(text: str | None) -> list[tuple[str, float]]:
    """Parse ``"kind[:strength],..."`` (strength in [0, 1], default 0.5).

    Examples
    --------
    >>> parse_corruptions("blur,occlusion:0.8")
    [('blur', 0.5), ('occlusion', 0.8)]
    """
    out = []
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        kind, _, strength = item.partition(":")
        if kind not in CORRUPTIONS:
            raise InputError(f"unknown corruption {kind!r} (known: {', '.join(CORRUPTIONS)})")
        try:
            s = float(strength) if strength else 0.5
        except ValueError as exc:
            raise InputError(f"corruption strength must be a number in [0, 1], got {strength!r}") from exc
        if not 0.0 <= s <= 1.0:
            raise InputError(f"corruption strength must be in [0, 1], got {s}")
        out.append((kind, s))
    return out


def _lighting(image, strength, rng, bright):
    img = image.astype(np.float32) / 255.0
    s = float(np.clip(strength * rng.uniform(0.85, 1.15), 0.0, 1.0))  # each frame's own exposure
    if bright:
        gain = 1.0 + 1.8 * s
        img = 1.0 - (1.0 - np.clip(img * gain, 0, 1)) ** (1.0 + s)
    else:
        img = img * (1.0 - 0.85 * s)
        img += rng.normal(0.0, 0.01 + 0.02 * s, img.shape)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def _look_rng(rng):
    """A generator for a corruption's look, drawn apart from ``rng``'s own stream (spawned from its
    seed sequence when it has one), so adding a look leaves the corruption's shapes as they were."""
    try:
        return rng.spawn(1)[0]
    except (AttributeError, TypeError, ValueError):  # a generator without a seed sequence
        return np.random.default_rng(rng.integers(2**63))


def _occlusion(image, mask, strength, rng):
    """Flushing water (a smooth veil) and bubbles, each frame with its own look.

    The veil's tint (white, bluish or pinkish), its brightness (clear water to murky), its
    opacity and blob size, and the bubbles' fill, rim width, rim shade (bright or dark, the
    refraction of the light behind them) and a specular glint on some frames are drawn from
    ``rng`` (the shapes) and a generator of its own (the looks), so the observer's mask is that
    of the shapes alone: it keeps the arm where it shows through (the occluder's opacity below
    one half; a glint's speck does not hide it).
    """
    look = _look_rng(rng)
    H, W = mask.shape
    img = image.astype(np.float32) / 255.0
    alpha = np.zeros((H, W), np.float32)
    colour = np.zeros((H, W, 3), np.float32)
    # flushing water: a smooth veil over part of the view
    if strength > 0:
        blobs = int(rng.integers(4, 9))
        g = rng.standard_normal((max(2, round(blobs * H / W)), blobs)).astype(np.float32)
        veil = cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)
        veil = np.clip((veil - 1.2 + 1.5 * strength) * rng.uniform(0.6, 1.0), 0, rng.uniform(0.8, 0.95))
        alpha = np.maximum(alpha, veil)
        tint = np.array([0.85, 0.88, 0.9]) + rng.uniform(-0.06, 0.06, 3)
        colour[:] = np.clip(tint * look.uniform(0.65, 1.05), 0, 1)
    hidden = alpha.copy()  # what hides the arm from an observer (a glint's speck does not)
    # bubbles: some of them on the arm
    ys, xs = np.nonzero(mask)
    n = round(4 + 16 * strength)
    fill, rim_alpha, rim_share = rng.uniform(0.35, 0.65), rng.uniform(0.3, 0.5), rng.uniform(0.1, 0.3)
    tint = np.clip(np.array([0.92, 0.94, 0.97]) + rng.uniform(-0.05, 0.03, 3), 0, 1).astype(np.float32)
    rim_tint = np.clip(tint * look.uniform(0.55, 1.05), 0, 1).astype(np.float32)
    glint = look.random() < 0.6  # a specular glint on each bubble, the light from one side
    glint_dir = look.uniform(0, 2 * np.pi)
    scale = W / 640.0
    for _ in range(n):
        if ys.size and rng.random() < 0.6:
            i = rng.integers(ys.size)
            c = (int(xs[i]), int(ys[i]))
        else:
            c = (int(rng.integers(W)), int(rng.integers(H)))
        rad = int(rng.uniform(4, 10 + 30 * strength) * scale)
        disc = np.zeros((H, W), np.float32)
        cv2.circle(disc, c, rad, 1.0, -1, cv2.LINE_AA)
        rim = np.zeros((H, W), np.float32)
        cv2.circle(rim, c, rad, 1.0, max(1, round(rad * rim_share)), cv2.LINE_AA)
        a = fill * disc + rim_alpha * rim
        colour = np.where((a > alpha)[..., None], np.where((rim > disc * 0.5)[..., None], rim_tint, tint), colour)
        alpha = np.maximum(alpha, a)
        hidden = np.maximum(hidden, a)
        if glint and rad >= 4:
            g = np.zeros((H, W), np.float32)
            gc = (int(c[0] + 0.45 * rad * np.cos(glint_dir)), int(c[1] + 0.45 * rad * np.sin(glint_dir)))
            cv2.circle(g, gc, max(1, round(0.18 * rad)), 0.9, -1, cv2.LINE_AA)
            colour = np.where((g > alpha)[..., None], np.float32(1.0), colour)
            alpha = np.maximum(alpha, g)
    img = (1 - alpha[..., None]) * img + alpha[..., None] * colour
    seen = mask & (hidden < 0.5)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8), seen


def _rotate(a, angle_deg, centre):
    M = cv2.getRotationMatrix2D(centre, angle_deg, 1.0)
    return cv2.warpAffine(a, M, (a.shape[1], a.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _blur(image, mask, strength, rng, centre):
    """Rotational motion blur; each frame's axis lies up to 4 % of the view off ``centre`` (the
    scope's axis is not the camera's), and the rotation speeds up or slows down during the
    exposure (the weights of the rotated copies ramp by up to 3x)."""
    look = _look_rng(rng)
    span = (1.0 + 7.0 * strength) * rng.uniform(0.8, 1.2) * (1 if rng.random() < 0.5 else -1)
    steps = max(3, int(abs(span) * 3))
    H, W = mask.shape
    centre = (centre[0] + look.uniform(-0.04, 0.04) * W, centre[1] + look.uniform(-0.04, 0.04) * H)
    weights = np.linspace(1.0, look.uniform(1.0, 3.0), steps)
    weights = (weights if look.random() < 0.5 else weights[::-1]) / weights.sum()
    acc = np.zeros(image.shape, np.float32)
    macc = np.zeros(mask.shape, np.float32)
    m = mask.astype(np.float32)
    for wgt, a in zip(weights, np.linspace(-span / 2, span / 2, steps), strict=True):
        acc += wgt * _rotate(image.astype(np.float32), a, centre)
        macc += wgt * _rotate(m, a, centre)
    img = np.clip(np.round(acc), 0, 255).astype(np.uint8)
    return img, macc >= 0.5


def _mask_noise(mask, strength, rng):
    H, W = mask.shape
    amp = 1.0 + 3.0 * strength
    fields = []
    for _ in range(2):
        g = rng.standard_normal((max(2, H // 24), max(2, W // 24))).astype(np.float32)
        fields.append(cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC) * amp)
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    warped = cv2.remap(mask.astype(np.float32), u + fields[0], v + fields[1], cv2.INTER_LINEAR) >= 0.5
    out = warped.copy()
    ys, xs = np.nonzero(warped)
    canvas = out.astype(np.uint8)
    for _ in range(round(2 + 10 * strength)):  # holes inside the arm
        if ys.size == 0:
            break
        i = rng.integers(ys.size)
        cv2.circle(canvas, (int(xs[i]), int(ys[i])), int(rng.integers(1, 3 + 3 * strength)), 0, -1)
    for _ in range(round(1 + 5 * strength)):  # spurious blobs anywhere
        c = (int(rng.integers(W)), int(rng.integers(H)))
        cv2.circle(canvas, c, int(rng.integers(2, 6 + 8 * strength)), 1, -1)
    return canvas.astype(bool)


def corrupt_frame(frame, corruptions, rng=None, *, camera=None):
    """Apply corruptions in order.

    Parameters
    ----------
    frame : RenderedFrame
    corruptions : list of (kind, strength)
        As returned by :func:`parse_corruptions`.
    rng : int or numpy Generator, optional
    camera : Camera, optional
        Its principal point is the centre of the rotational blur (image centre otherwise).

    Returns
    -------
    image : (H, W, 3) uint8 ndarray
    mask : (H, W) bool ndarray
        The mask as an observer would segment it.
    """
    rng = np.random.default_rng(rng)
    image, mask = frame.image, frame.mask
    H, W = mask.shape
    centre = (camera.cx, camera.cy) if camera is not None else ((W - 1) / 2, (H - 1) / 2)
    for kind, s in corruptions:
        if kind == "bright":
            image = _lighting(image, s, rng, True)
        elif kind == "dark":
            image = _lighting(image, s, rng, False)
        elif kind == "occlusion":
            image, mask = _occlusion(image, mask, s, rng)
        elif kind == "blur":
            image, mask = _blur(image, mask, s, rng, centre)
        elif kind == "mask-noise":
            mask = _mask_noise(mask, s, rng)
        else:
            raise InputError(f"unknown corruption {kind!r} (known: {', '.join(CORRUPTIONS)})")
    return image, mask


def vary_arm(arm: ArmConfig, variant: str) -> ArmConfig:
    """An arm variant of the paper's Table 4 (see module docstring).

    Examples
    --------
    >>> a = ArmConfig((18.0, 16.0), 5.0, 6.0, 2.0)
    >>> vary_arm(a, "thick").radius, vary_arm(a, "three-segment").segment_lengths
    (2.4, (18.0, 16.0, 12.0))
    """
    if variant == "thick":
        return arm.replace(radius=arm.radius * 1.2)
    if variant == "thin":
        return arm.replace(radius=arm.radius * 0.8)
    if variant in ("long", "short"):
        f = 1.2 if variant == "long" else 0.8
        return arm.replace(
            segment_lengths=tuple(x * f for x in arm.segment_lengths),
            proximal_length=arm.proximal_length * f,
            tip_length=arm.tip_length * f,
        )
    if variant == "three-segment":
        return arm.replace(segment_lengths=(*arm.segment_lengths, 0.75 * arm.segment_lengths[-1]))
    raise InputError(f"unknown arm variant {variant!r} (known: {', '.join(VARIANTS)})")
