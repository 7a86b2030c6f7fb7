"""Exact synthetic renderer of the flexible arm: mask, colour image and depth map.

The arm is a solid tube of radius ``r`` around its PCC backbone (SPEC section 3), the union of
the discs normal to the backbone, closed by flat end discs. Its silhouette is the union of the
images of the short convex pieces between consecutive discs: each piece is the convex hull of
two disc rims, projected through the full OpenCV camera model (with distortion) and filled at
``supersample`` times the resolution with sub-pixel vertices (moved in by the half pixel that
OpenCV's fill adds), then box-filtered. The mask is that coverage thresholded at one half; along
the boundary it is within a quarter pixel of the exact silhouette, with no bias
(``tests/test_render.py`` checks both against an independent ray caster).

The colour image and the depth map come from casting each pixel's ray (through the inverse
distortion) against the same discs: the first disc a ray meets gives the depth and, with the
disc's centre, the surface normal for shading.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from ...camera import project_points_fast, transform_points, undistort_points
from ..model.arm import arm_frames
from ..model.scene import Scene

__all__ = [
    "DEFAULT_LOOK",
    "ImageLook",
    "RenderedFrame",
    "cast_rays",
    "draw_look",
    "render_coverage",
    "render_coverage_box",
    "render_frame",
    "render_mask",
    "render_mask_coarse",
    "tube_discs",
]

_SHIFT = 4  # sub-pixel bits for cv2.fillConvexPoly
_NEAR_MM = 0.05


def tube_discs(scene: Scene, pose, *, step_mm: float = 0.25):
    """Backbone samples of the tube in the camera frame.

    Returns
    -------
    centres : (K, 3) ndarray
        Disc centres (mm, camera frame).
    frames : (K, 3, 3) ndarray
        Columns: tangent, normal, binormal (camera frame).
    s : (K,) ndarray
        Arc lengths of the discs (mm).
    """
    arm = scene.arm
    k = max(int(np.ceil(arm.length / step_mm)) + 1, 2)
    s = np.linspace(0.0, arm.length, k)
    P, F = arm_frames(arm, pose, s)
    R = scene.T_cam_robot[:3, :3]
    return transform_points(scene.T_cam_robot, P), np.einsum("ij,kjl->kil", R, F), s


def _rims(centres, frames, radius, n_rim):
    a = np.linspace(0.0, 2.0 * np.pi, n_rim, endpoint=False)
    # circumscribe slightly so the polygon's mean radius is the circle's
    rr = radius / np.sqrt(np.cos(np.pi / n_rim))
    ring = np.cos(a)[:, None] * frames[:, None, :, 1] + np.sin(a)[:, None] * frames[:, None, :, 2]
    return centres[:, None, :] + rr * ring  # (K, n_rim, 3)


def _fill_pieces(canvas, fixed, pieces, value, grow: float = 0.0):
    """Fill the convex hull of each piece's points, moved in by OpenCV's half-pixel overfill.

    ``cv2.fillConvexPoly`` sets every pixel whose centre lies within about half a pixel of the
    polygon (a disc of radius 10 px comes out 10.5 px in radius: 10 % too much area at one
    sample per pixel, 3 % at four). Each hull's edges are moved inwards by half a canvas pixel
    (less ``grow``) first, so that the pixels set are those whose centre is inside the piece
    (grown by ``grow`` canvas pixels); a piece narrower than two pixels is filled as it is.

    Parameters
    ----------
    canvas : (h, w) uint8 ndarray
    fixed : (N, 2) int32 ndarray
        Points in canvas pixels with ``_SHIFT`` fractional bits.
    pieces : list of (start, stop)
        Each piece is ``fixed[start:stop]``.
    value : int
    grow : float
        Canvas pixels by which the pieces are grown (0.5: OpenCV's own fill).
    """
    if not pieces:
        return
    hulls = [cv2.convexHull(fixed[a:b])[:, 0] for a, b in pieces]
    sizes = np.array([len(h) for h in hulls])
    first = np.cumsum(sizes) - sizes
    P = np.concatenate(hulls).astype(float)
    own = np.repeat(np.arange(len(hulls)), sizes)
    i = np.arange(len(P)) - first[own]
    nxt = first[own] + (i + 1) % sizes[own]
    prv = first[own] + (i - 1) % sizes[own]
    edge = P[nxt] - P
    length = np.hypot(edge[:, 0], edge[:, 1])
    cross = P[:, 0] * edge[:, 1] - P[:, 1] * edge[:, 0]
    twice_area = np.add.reduceat(cross, first)  # signed: the hull's orientation
    perimeter = np.add.reduceat(length, first)
    normal = np.column_stack([-edge[:, 1], edge[:, 0]]) / np.maximum(length, 1e-12)[:, None]
    normal *= np.sign(twice_area)[own, None]  # pointing into the hull
    n0 = normal[prv]
    # the vertex where the two moved edges meet (a zero-length edge takes its neighbour's normal)
    n0 = np.where((length[prv] > 0)[:, None], n0, normal)
    n1 = np.where((length > 0)[:, None], normal, n0)
    half = 0.5 * (1 << _SHIFT)
    inset = (0.5 - float(grow)) * (1 << _SHIFT)
    moved = P + inset * (n0 + n1) / np.maximum(1.0 + np.sum(n0 * n1, axis=1), 0.5)[:, None]
    moved = np.round(moved).astype(np.int32)
    # move in only hulls at least two pixels wide (area / perimeter bounds the inradius below)
    wide = (sizes >= 3) & (0.5 * np.abs(twice_area) > 2.0 * half * perimeter)
    for h, a, m, w in zip(hulls, first.tolist(), sizes.tolist(), wide.tolist(), strict=True):
        cv2.fillConvexPoly(canvas, moved[a : a + m] if w else h, value, lineType=cv2.LINE_8, shift=_SHIFT)


def render_coverage(scene: Scene, pose, *, supersample: int = 4, n_rim: int | None = None, step_mm: float = 0.25):
    """Fraction of each pixel covered by the arm, shape ``(H, W)``, float32 in [0, 1].

    Parameters
    ----------
    scene : Scene
    pose : PCCPose or (n + 2,) array_like
    supersample : int
        Sub-samples per pixel along each axis (4 gives boundaries to 1/8 px).
    n_rim : int, optional
        Points on each disc rim; by default enough that the rim polygon stays within 0.05 px
        of the circle at the largest projected radius.
    step_mm : float
        Spacing of the discs along the backbone.
    """
    H, W = scene.camera.shape
    cov = np.zeros((H, W), np.float32)
    small, (v0, v1, u0, u1) = render_coverage_box(scene, pose, supersample=supersample, n_rim=n_rim, step_mm=step_mm)
    if small is not None:
        cov[v0:v1, u0:u1] = small.astype(np.float32) / 255.0
    return cov


def render_coverage_box(scene: Scene, pose, *, supersample: int = 4, n_rim: int | None = None, step_mm: float = 0.25):
    """The coverage of :func:`render_coverage` on the arm's bounding box only.

    Returns ``(small, (v0, v1, u0, u1))``: ``small`` is a ``(v1 - v0, u1 - u0)`` uint8 array,
    255 times the covered fraction of the image's pixels ``[v0:v1, u0:u1]`` (every pixel
    outside the box is uncovered), or None when no part of the arm is in view. A caller
    comparing with a mask (the silhouette fit's :meth:`pixel_misfit`) then works on the box,
    not on the whole image.
    """
    cam = scene.camera
    H, W = cam.shape
    S = int(supersample)
    if S < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    centres, frames, _ = tube_discs(scene, pose, step_mm=step_mm)
    K = len(centres)
    r = scene.arm.radius
    if n_rim is None:  # per disc: the rim polygon within 0.05 px of the circle
        r_px = max(cam.fx, cam.fy) * r / np.maximum(centres[:, 2] - r, 0.5)
        n_disc = np.clip(np.ceil(np.pi * np.sqrt(r_px / 0.1) / 8) * 8, 16, 160).astype(int)
    else:
        n_disc = np.full(K, int(n_rim))
    offsets = np.concatenate([[0], np.cumsum(n_disc)])
    pts = np.empty((offsets[-1], 3))
    for n in np.unique(n_disc):
        sel = np.nonzero(n_disc == n)[0]
        ring = _rims(centres[sel], frames[sel], r, int(n)).reshape(-1, 3)
        idx = (offsets[sel][:, None] + np.arange(n)[None, :]).ravel()
        pts[idx] = ring
    z = pts[:, 2]
    r_valid = cam.max_valid_radius()
    with np.errstate(divide="ignore", invalid="ignore"):
        rn = np.hypot(pts[:, 0], pts[:, 1]) / z
    valid = (z > _NEAR_MM) & (rn < 0.98 * r_valid)
    uv = np.zeros((pts.shape[0], 2))
    if valid.any():
        uv[valid] = project_points_fast(cam, pts[valid])
    ok_disc = np.logical_and.reduceat(valid, offsets[:-1])
    if not ok_disc.any():
        return None, (0, 0, 0, 0)
    good = uv[np.repeat(ok_disc, n_disc)]
    margin = 2
    u0 = int(max(np.floor(good[:, 0].min()) - margin, 0))
    v0 = int(max(np.floor(good[:, 1].min()) - margin, 0))
    u1 = int(min(np.ceil(good[:, 0].max()) + margin, W))
    v1 = int(min(np.ceil(good[:, 1].max()) + margin, H))
    if u1 <= u0 or v1 <= v0:
        return None, (0, 0, 0, 0)
    canvas = np.zeros(((v1 - v0) * S, (u1 - u0) * S), np.uint8)
    # fine pixel centre j has coarse coordinate (j + 0.5) / S - 0.5
    fine = (uv - [u0, v0] + 0.5) * S - 0.5
    lim = float(1 << (30 - _SHIFT))
    ok_disc &= np.logical_and.reduceat(np.all(np.abs(fine) < lim, axis=1), offsets[:-1])
    fixed = np.round(fine * (1 << _SHIFT)).astype(np.int32)
    pieces = [(offsets[k], offsets[k + 2]) for k in np.nonzero(ok_disc[:-1] & ok_disc[1:])[0]]
    _fill_pieces(canvas, fixed, pieces, 255)
    small = cv2.resize(canvas, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
    return small, (v0, v1, u0, u1)


def render_mask_coarse(
    scene: Scene, pose, *, n_rim: int = 16, step_mm: float = 1.0, grow_px: float = 0.0
) -> np.ndarray:
    """Binary mask of the arm at one sample per pixel (about 0.4 ms).

    The silhouette fit tests the same pieces without drawing them
    (:func:`poseflex_classic.flex.fit._kernel.hull_cover`); this mask is the reference its tests
    compare with.

    The same pieces as :func:`render_coverage` (convex hulls of consecutive disc rims through the
    full camera model) filled straight into a ``uint8`` canvas, without supersampling: equal to
    ``render_coverage(scene, pose, supersample=1, n_rim=n_rim, step_mm=step_mm) >= 0.5`` at a
    fraction of its cost. Pixels are set when their centre is inside a piece, or within
    ``grow_px`` of it (the silhouette fit's self-occlusion test allows half a pixel).
    """
    cam = scene.camera
    H, W = cam.shape
    centres, frames, _ = tube_discs(scene, pose, step_mm=step_mm)
    n = int(n_rim)
    pts = _rims(centres, frames, scene.arm.radius, n)  # (K, n, 3)
    z = pts[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        rn = np.hypot(pts[..., 0], pts[..., 1]) / z
    ok = np.all((z > _NEAR_MM) & (rn < 0.98 * cam.max_valid_radius()), axis=1)
    out = np.zeros((H, W), np.uint8)
    if not ok.any():
        return out.view(bool)
    uv = np.zeros((*pts.shape[:2], 2))
    uv[ok] = project_points_fast(cam, pts[ok].reshape(-1, 3)).reshape(-1, n, 2)
    lim = float(1 << (30 - _SHIFT))
    ok &= np.all(np.abs(uv) < lim, axis=(1, 2))
    fixed = np.round(uv * (1 << _SHIFT)).astype(np.int32).reshape(-1, 2)
    pieces = [(k * n, (k + 2) * n) for k in np.nonzero(ok[:-1] & ok[1:])[0]]
    _fill_pieces(out, fixed, pieces, 1, grow_px)
    return out.view(bool)


def render_mask(scene: Scene, pose, **kwargs) -> np.ndarray:
    """Binary mask of the arm, shape ``(H, W)``, bool; see :func:`render_coverage`."""
    return render_coverage(scene, pose, **kwargs) >= 0.5


_TILE = 32  # pixels per side of the blocks of rays cached and cast together
_RAY_CACHE: OrderedDict = OrderedDict()  # camera -> (rays (H, W, 2), tiles done (h, w))
_RAY_CACHE_SIZE = 4


def _pixel_rays(camera, uv):
    """``undistort_points(camera, uv)``, from a per-camera cache when ``uv`` are whole pixels.

    The undistorted ray of a pixel depends on the camera alone, so it is computed once, by
    ``_TILE`` x ``_TILE`` blocks as frames first need them, and kept for the last
    ``_RAY_CACHE_SIZE`` cameras (about 5 MB each at 640 x 480). ``cv2.undistortPoints`` treats
    each point on its own, so the values are those of a direct call, bit for bit.
    """
    H, W = camera.shape
    iu, iv = uv[:, 0].astype(np.int64), uv[:, 1].astype(np.int64)
    whole = len(uv) > 0 and np.array_equal(iu, uv[:, 0]) and np.array_equal(iv, uv[:, 1])
    if not whole or iu.min() < 0 or iv.min() < 0 or iu.max() >= W or iv.max() >= H:
        return undistort_points(camera, uv)
    key = (camera.K.tobytes(), np.asarray(camera.dist, float).tobytes(), H, W)
    entry = _RAY_CACHE.get(key)
    if entry is None:
        entry = (np.zeros((H, W, 2)), np.zeros((-(-H // _TILE), -(-W // _TILE)), bool))
        _RAY_CACHE[key] = entry
        while len(_RAY_CACHE) > _RAY_CACHE_SIZE:
            _RAY_CACHE.popitem(last=False)
    else:
        _RAY_CACHE.move_to_end(key)
    grid, done = entry
    need = np.zeros_like(done)
    need[iv // _TILE, iu // _TILE] = True
    need &= ~done
    if need.any():
        blocks = []
        for ty, tx in zip(*np.nonzero(need), strict=True):
            v, u = np.mgrid[ty * _TILE : min((ty + 1) * _TILE, H), tx * _TILE : min((tx + 1) * _TILE, W)]
            blocks.append(np.column_stack([u.ravel(), v.ravel()]))
        px = np.concatenate(blocks)
        grid[px[:, 1], px[:, 0]] = undistort_points(camera, px.astype(float))
        done |= need
    return grid[iv, iu]


def _disc_boxes(centres, r):
    """Per disc, a box ``(x0, x1, y0, y1)`` in normalised image coordinates holding every ray
    that meets the disc (infinite for discs reaching the near plane).

    A ray ``(x, y, 1)`` meets a disc at a point within ``r`` of its centre, so inside the ball
    around it; ``x / z`` over the ball's bounding cube (all at ``z > 0``) is extreme at a corner.
    The ball is enlarged by a millionth so that rounding never leaves out a disc the ray test
    would have kept.
    """
    rr = r * (1.0 + 1e-6) + 1e-9
    c = centres
    front = c[:, 2] - rr > _NEAR_MM
    zs = np.where(front, c[:, 2], 1.0)[:, None] + np.array([-rr, rr])[None, :]  # (K, 2)
    boxes = np.empty((len(c), 4))
    for j in range(2):
        ends = (c[:, j, None] + np.array([-rr, rr])[None, :])[:, :, None] / zs[:, None, :]  # (K, 2, 2)
        ends = ends.reshape(len(c), 4)
        boxes[:, 2 * j] = np.where(front, ends.min(axis=1), -np.inf)
        boxes[:, 2 * j + 1] = np.where(front, ends.max(axis=1), np.inf)
    return boxes


def cast_rays(scene: Scene, pose, uv_px, *, step_mm: float = 0.25, grow: float = 0.0, chunk: int = 4096):
    """Cast the rays of pixels against the tube.

    Parameters
    ----------
    scene : Scene
    pose : PCCPose or array_like
    uv_px : (N, 2) array_like
        Pixel coordinates.
    grow : float
        Extra radius (mm) so that boundary pixels still get a surface for shading.
    chunk : int
        At most this many rays are tested at once.

    Returns
    -------
    depth : (N,) ndarray
        Camera z of the first hit (mm), NaN where the ray misses.
    normal : (N, 3) ndarray
        Unit outward surface normal at the hit, camera frame (NaN on a miss).
    s_hit : (N,) ndarray
        Arc length of the disc hit (mm), NaN on a miss.

    Notes
    -----
    The rays are tested by ``_TILE``-pixel blocks of the image, each against the discs whose
    box (:func:`_disc_boxes`) meets the block's rays: a disc left out could not have been hit,
    and the first disc hit is that of a test against every disc.
    """
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    centres, frames, s = tube_discs(scene, pose, step_mm=step_mm)
    tang = frames[:, :, 0]
    r = scene.arm.radius + grow
    xy = _pixel_rays(scene.camera, uv)
    rays = np.column_stack([xy, np.ones(len(xy))])  # z = 1: t is the depth itself
    N = len(rays)
    depth = np.full(N, np.nan)
    normal = np.full((N, 3), np.nan)
    s_hit = np.full(N, np.nan)
    if N == 0:
        return depth, normal, s_hit
    ct = np.einsum("kj,kj->k", centres, tang)  # (K,)
    cc = np.einsum("kj,kj->k", centres, centres)
    boxes = _disc_boxes(centres, r)
    # group the rays by image block (stable: within a block, the callers' order)
    with np.errstate(invalid="ignore"):
        block = np.floor(uv[:, 1] / _TILE) * 1e6 + np.floor(uv[:, 0] / _TILE)
    block = np.nan_to_num(block, nan=-1.0)
    order = np.argsort(block, kind="stable")
    cuts = np.nonzero(np.diff(block[order]))[0] + 1
    groups = []
    for g in np.split(order, cuts):
        groups.extend(g[a : a + chunk] for a in range(0, len(g), chunk))
    for ids in groups:
        d = rays[ids]
        x, y = d[:, 0], d[:, 1]
        sel = np.nonzero(
            (boxes[:, 0] <= x.max()) & (boxes[:, 1] >= x.min()) & (boxes[:, 2] <= y.max()) & (boxes[:, 3] >= y.min())
        )[0]
        if sel.size == 0 or not np.all(np.isfinite(d)):
            sel = np.arange(len(centres))
        dt = d @ tang[sel].T  # (n, m)
        dc = d @ centres[sel].T
        dd = np.einsum("nj,nj->n", d, d)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ct[None, sel] / dt
            # |t d - c|^2 without forming the (n, m, 3) array
            dist2 = t * t * dd - 2.0 * t * dc + cc[None, sel]
        inside = (dist2 <= r * r) & (t > _NEAR_MM) & np.isfinite(t)
        tt = np.where(inside, t, np.inf)
        k = np.argmin(tt, axis=1)
        tk = tt[np.arange(len(d)), k]
        got = np.isfinite(tk)
        idx = np.nonzero(got)[0]
        if idx.size == 0:
            continue
        kk = sel[k[idx]]
        p = tk[idx, None] * d[idx]
        radial = p - centres[kk]
        radial -= np.einsum("nj,nj->n", radial, tang[kk])[:, None] * tang[kk]
        rn = np.linalg.norm(radial, axis=1)
        n_side = radial / np.maximum(rn, 1e-12)[:, None]
        is_end = (kk == 0) | (kk == len(centres) - 1)
        cap = is_end & (rn < 0.97 * scene.arm.radius)
        n_cap = np.where((kk == 0)[:, None], -tang[kk], tang[kk])
        nrm = np.where(cap[:, None], n_cap, n_side)
        out = ids[idx]
        depth[out] = tk[idx]
        normal[out] = nrm
        s_hit[out] = s[kk]
    return depth, normal, s_hit


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered frame.

    Attributes
    ----------
    mask : (H, W) bool ndarray
    image : (H, W, 3) uint8 ndarray
        RGB.
    depth : (H, W) float32 ndarray
        Camera z (mm) of the arm's surface, 0 where there is no arm.
    coverage : (H, W) float32 ndarray
        Anti-aliased coverage of the arm, in [0, 1].
    """

    mask: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    coverage: np.ndarray


def _fractal_noise(shape, rng, octaves=(4, 8, 16, 48), weights=(1.0, 0.6, 0.35, 0.2)):
    H, W = shape
    out = np.zeros(shape, np.float32)
    for o, w in zip(octaves, weights, strict=True):
        h = max(2, round(o * H / W))
        g = rng.standard_normal((h, o)).astype(np.float32)
        out += w * cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)
    out -= out.mean()
    out /= out.std() + 1e-6
    return out


@dataclass(frozen=True)
class ImageLook:
    """How one rendered image looks: tissue, metal, highlights and light (not the geometry).

    Every frame draws its own look (:func:`draw_look`), so a segmenter meets many tissues,
    metals and lights, not one; :data:`DEFAULT_LOOK` is the single look of earlier versions.

    Attributes
    ----------
    tissue_rgb : (3,) tuple of float
        Mean tissue colour in [0, 1] (red to pink to orange mucosa).
    texture : float
        Contrast of the coarse tissue texture (relative).
    fine_texture : float
        Contrast of the fine texture.
    vessels : (int, int)
        Range of the number of vessels.
    vessel_depth : float
        How much a vessel darkens the tissue (0-1).
    metal_rgb : (3,) tuple of float
        Diffuse colour of the metal (grey with a slight cool or warm tint).
    spec_exponent : float
        Phong exponent of the sharp highlight (higher: a narrower highlight).
    spec_strength : float
        Peak of the sharp highlight.
    sheen : float
        Peak of the broad highlight.
    depth_ref_mm : float
        Distance at which the light on the metal is 1.5 times the light at twice that distance.
    falloff_power : float
        Power of the cosine fall-off of the light across the view.
    ambient : float
        Light left at the view's edge, before the dark border.
    border : float
        Radius of the dark circular border, as a share of the image diagonal.
    """

    tissue_rgb: tuple = (0.78, 0.36, 0.32)
    texture: float = 0.12
    fine_texture: float = 0.04
    vessels: tuple = (4, 9)
    vessel_depth: float = 0.35
    metal_rgb: tuple = (0.60, 0.62, 0.66)
    spec_exponent: float = 40.0
    spec_strength: float = 0.8
    sheen: float = 0.2
    depth_ref_mm: float = 15.0
    falloff_power: float = 3.0
    ambient: float = 0.25
    border: float = 0.56


DEFAULT_LOOK = ImageLook()


def draw_look(rng=None) -> ImageLook:
    """A random :class:`ImageLook`: every attribute uniform on a plausible range.

    Examples
    --------
    >>> a, b = draw_look(0), draw_look(1)
    >>> a != b, a == draw_look(0), a.tissue_rgb[0] > 1.4 * a.tissue_rgb[2]
    (True, True, True)
    """
    rng = np.random.default_rng(rng)
    red = rng.uniform(0.62, 0.92)
    tissue = (red, red * rng.uniform(0.3, 0.52), red * rng.uniform(0.25, 0.5))
    albedo = rng.uniform(0.4, 0.8)
    tint = rng.uniform(-0.04, 0.04, 3) + np.array([-0.02, 0.0, 0.03]) * rng.uniform(0.0, 1.5)
    metal = tuple(float(x) for x in np.clip(albedo * (1.0 + tint), 0.05, 1.0))
    return ImageLook(
        tissue_rgb=tuple(float(x) for x in tissue),
        texture=float(rng.uniform(0.06, 0.2)),
        fine_texture=float(rng.uniform(0.02, 0.07)),
        vessels=(int(rng.integers(1, 6)), int(rng.integers(7, 14))),
        vessel_depth=float(rng.uniform(0.2, 0.5)),
        metal_rgb=metal,
        spec_exponent=float(np.exp(rng.uniform(np.log(10.0), np.log(100.0)))),
        spec_strength=float(rng.uniform(0.4, 1.0)),
        sheen=float(rng.uniform(0.05, 0.3)),
        depth_ref_mm=float(rng.uniform(10.0, 30.0)),
        falloff_power=float(rng.uniform(2.0, 4.5)),
        ambient=float(rng.uniform(0.15, 0.4)),
        border=float(rng.uniform(0.5, 0.62)),
    )


def tissue_image(shape, rng, look: ImageLook = DEFAULT_LOOK) -> np.ndarray:
    """Textured tissue with vessels in ``look``'s colours, float32 RGB in [0, 1], shape ``(H, W, 3)``.

    Texture and vessel sizes scale with the image width (640 px: the sizes of the default look).
    """
    H, W = shape
    scale = W / 640.0
    n = _fractal_noise(shape, rng)
    fine = _fractal_noise(shape, rng, octaves=(64, 128), weights=(1.0, 0.7))
    base = np.asarray(look.tissue_rgb, np.float32)
    img = base[None, None, :] * (1.0 + look.texture * n[..., None] + look.fine_texture * fine[..., None])
    img[..., 1] *= 1.0 - (2.0 / 3.0) * look.texture * n
    vessels = np.zeros(shape, np.float32)
    lo, hi = look.vessels
    for _ in range(int(rng.integers(lo, max(hi, lo + 1)))):  # meandering vessels: a smoothed random walk
        steps = int(rng.integers(40, 90))
        heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.12, steps))
        step = rng.uniform(4, 9) * scale
        pts = np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]) * step, axis=0)
        pts += rng.uniform([0, 0], [W, H])
        thick = max(1, round(int(rng.integers(1, 4)) * scale))
        cv2.polylines(vessels, [np.round(pts).astype(np.int32)], False, 1.0, thick, cv2.LINE_AA)
    vessels = cv2.GaussianBlur(vessels, (0, 0), 1.5 * scale)
    img *= 1.0 - look.vessel_depth * vessels[..., None] * np.array([0.6, 1.0, 0.9], np.float32)
    return np.clip(img, 0, 1)


def vignetting(camera, look: ImageLook = DEFAULT_LOOK) -> np.ndarray:
    """Endoscope illumination falloff with a dark circular border, shape ``(H, W)`` float32."""
    H, W = camera.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    r = np.hypot(u - camera.cx, v - camera.cy)
    r0 = look.border * np.hypot(W, H)
    edge = np.clip((r0 - r) / (0.06 * r0), 0, 1)
    field = np.cos(np.arctan(r / camera.fx)) ** look.falloff_power
    return (edge * (look.ambient + (1.0 - look.ambient) * field)).astype(np.float32)


def shade_arm(normal, depth, rays, look: ImageLook = DEFAULT_LOOK) -> np.ndarray:
    """Metal under a light at the camera: ambient, diffuse, a sharp and a broad specular lobe."""
    view = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    ndv = np.clip(np.einsum("...j,...j->...", normal, view), 0.0, 1.0)
    falloff = np.clip(2.0 * look.depth_ref_mm / (depth + look.depth_ref_mm), 0.3, 1.3)
    diffuse = 0.3 + 0.917 * np.sqrt(ndv)  # 0.18 + 0.55 sqrt(ndv) over the default grey's 0.6
    spec = look.spec_strength * ndv**look.spec_exponent + look.sheen * ndv**6
    grey = (diffuse * falloff)[..., None] * np.asarray(look.metal_rgb) + spec[..., None]
    return np.clip(grey, 0, 1)


def render_frame(
    scene: Scene, pose, rng=None, *, supersample: int = 4, noise: float = 2.0, look: ImageLook | None = None
) -> RenderedFrame:
    """Mask, colour image and depth map of the arm in ``pose``.

    Parameters
    ----------
    scene : Scene
    pose : PCCPose or array_like
    rng : int or numpy Generator, optional
        Source of the tissue texture and sensor noise.
    noise : float
        Standard deviation of the sensor noise in 8-bit grey levels.
    look : ImageLook, optional
        Tissue, metal and light; drawn from ``rng`` (:func:`draw_look`) when None, so images
        vary from frame to frame. The mask, depth and coverage do not depend on it.
    """
    rng = np.random.default_rng(rng)
    if look is None:
        look = draw_look(rng)
    cam = scene.camera
    H, W = cam.shape
    cov = render_coverage(scene, pose, supersample=supersample)
    mask = cov >= 0.5
    depth = np.zeros((H, W), np.float32)
    img = tissue_image((H, W), rng, look)
    ys, xs = np.nonzero(cov > 0)
    if ys.size:
        uv = np.column_stack([xs, ys]).astype(float)
        d, nrm, _ = cast_rays(scene, pose, uv, grow=0.25)
        hit = np.isfinite(d)
        xy = _pixel_rays(cam, uv[hit])
        rays = np.column_stack([xy, np.ones(len(xy))])
        col = shade_arm(nrm[hit], d[hit], rays, look)
        a = cov[ys[hit], xs[hit], None]
        img[ys[hit], xs[hit]] = (1 - a) * img[ys[hit], xs[hit]] + a * col
        inmask = hit & mask[ys, xs]
        depth[ys[inmask], xs[inmask]] = d[inmask]
        # boundary pixels the grown rays still missed keep a flat grey
        miss = ~hit
        a = cov[ys[miss], xs[miss], None]
        img[ys[miss], xs[miss]] = (1 - a) * img[ys[miss], xs[miss]] + a * 0.35
    img *= vignetting(cam, look)[..., None]
    img = img * 255.0 + rng.normal(0.0, noise, img.shape)
    image = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return RenderedFrame(mask=mask, image=image, depth=depth, coverage=cov)
