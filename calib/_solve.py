"""Solving for the intrinsics: OpenCV's calibration, outliers, model selection, plausibility.

The solver is ``cv2.calibrateCameraExtended`` (Zhang 2000, with OpenCV's distortion model), or
``cv2.calibrateCameraROExtended`` (Strobl & Hirzinger 2011, "releasing" the board points for a
board that is not perfectly flat). Around it:

- outliers: single corners whose residual exceeds five robust sigmas of all residuals, and views
  whose other corners still fit far worse than the median view (``> max(2.5 median, median +
  5 MAD)``) or with more than 20 % outlier corners;
- model selection: which distortion terms to free is chosen by the reprojection error on views
  held out of the fit (k-fold cross-validation; the held-out view's pose is fitted with the
  trained intrinsics by ``solvePnP``), not by the training RMS, which always prefers more terms;
- plausibility: warnings for a principal point far from the centre, fx/fy far from 1, radial
  distortion that folds back inside the image (the "exploding k3"), and parameters whose
  standard deviation exceeds their value.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from poseflex_classic.camera import Camera
from poseflex_classic.errors import InputError

from ._board import Board
from ._detect import Detection

__all__ = [
    "MODELS",
    "Calibration",
    "Outlier",
    "ViewResult",
    "calibrate",
    "flags_for_model",
    "parse_model",
    "plausibility_warnings",
    "select_model",
]

# Distortion terms a model may free; 'p' is the tangential pair p1, p2.
TERMS = ("k1", "k2", "p", "k3", "k4", "k5", "k6")

# Candidates for model selection, simplest first.
MODELS: tuple[tuple[str, ...], ...] = (
    ("k1",),
    ("k1", "k2"),
    ("k1", "k2", "p"),
    ("k1", "k2", "k3"),
    ("k1", "k2", "p", "k3"),
    ("k1", "k2", "k3", "k4", "k5", "k6"),
    ("k1", "k2", "p", "k3", "k4", "k5", "k6"),
)

_ALIASES = {
    "opencv": ("k1", "k2", "p", "k3"),
    "plumb_bob": ("k1", "k2", "p", "k3"),
    "rational": ("k1", "k2", "p", "k3", "k4", "k5", "k6"),
    "none": (),
}

STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def parse_model(model: str | Sequence[str]) -> tuple[str, ...]:
    """Distortion terms to free from ``'k1,k2,p,k3'``, an alias or a sequence of terms.

    Aliases: ``'opencv'`` / ``'plumb_bob'`` (k1, k2, p, k3: OpenCV's default, flags 0),
    ``'rational'`` (all eight), ``'none'``. ``'p1'`` or ``'p2'`` stand for the tangential pair.

    Examples
    --------
    >>> parse_model("k1,k2,p1,p2")
    ('k1', 'k2', 'p')
    """
    if isinstance(model, str):
        key = model.strip().lower()
        if key in _ALIASES:
            return _ALIASES[key]
        items = [t.strip().lower() for t in key.split(",") if t.strip()]
    else:
        items = [str(t).strip().lower() for t in model]
    terms = set()
    for t in items:
        t = "p" if t in ("p1", "p2", "p1p2", "tangential") else t
        if t not in TERMS:
            raise InputError(
                f"model: unknown distortion term {t!r} (use k1..k6, p for p1/p2, or opencv, "
                "rational, none, auto)"
            )
        terms.add(t)
    return tuple(t for t in TERMS if t in terms)


def model_name(terms: Sequence[str]) -> str:
    """``'k1,k2,p1,p2,k3'`` for ``('k1', 'k2', 'p', 'k3')``."""
    out = []
    for t in terms:
        out.extend(["p1", "p2"] if t == "p" else [t])
    return ",".join(out) if out else "none"


def flags_for_model(terms: Sequence[str]) -> int:
    """OpenCV calibration flags that free exactly ``terms``.

    Examples
    --------
    >>> flags_for_model(("k1", "k2", "p"))  # FIX_K3|K4|K5|K6, as in OpenCV's calib1 test
    14464
    >>> flags_for_model(("k1", "k2", "p", "k3"))
    0
    """
    import cv2

    terms = set(terms)
    flags = 0
    if terms & {"k4", "k5", "k6"}:
        flags |= cv2.CALIB_RATIONAL_MODEL
    for t, f in (
        ("k1", cv2.CALIB_FIX_K1),
        ("k2", cv2.CALIB_FIX_K2),
        ("k3", cv2.CALIB_FIX_K3),
        ("k4", cv2.CALIB_FIX_K4),
        ("k5", cv2.CALIB_FIX_K5),
        ("k6", cv2.CALIB_FIX_K6),
    ):
        if t not in terms:
            flags |= f
    if not flags & cv2.CALIB_RATIONAL_MODEL:
        flags &= ~(cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6)
        flags |= cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6
        if terms == {"k1", "k2", "p", "k3"}:
            flags = 0
    if "p" not in terms:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    return int(flags)


@dataclass(frozen=True, eq=False)
class ViewResult:
    """One view used in the solution.

    Attributes
    ----------
    source : str
    ids : (N,) ndarray of int
    uv_px : (N, 2) ndarray
        Detected corners.
    residual_px : (N, 2) ndarray
        Projected minus detected, pixels.
    rvec, tvec : (3,) ndarray
        Board pose: ``p_cam = R(rvec) p_board + tvec`` (mm).
    rms_px : float
    """

    source: str
    ids: np.ndarray
    uv_px: np.ndarray
    residual_px: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    rms_px: float


@dataclass(frozen=True)
class Outlier:
    """A view or a corner that does not fit the others, and why."""

    source: str
    kind: str  # 'view' or 'point'
    reason: str
    corner_id: int = -1


@dataclass(frozen=True, eq=False)
class Calibration:
    """The result of :func:`calibrate`.

    Attributes
    ----------
    camera : Camera
    board : Board
    rms_px : float
        RMS reprojection error over all corners used.
    flags : int
        The OpenCV flags of the final solve.
    model : tuple of str
        Freed distortion terms (``'p'`` is the tangential pair).
    std : dict
        One-sigma standard deviations of fx, fy, cx, cy and the freed distortion terms.
    views : tuple of ViewResult
    rejected : tuple of (source, reason)
        Images not used: unreadable, no board, dropped outliers.
    outliers : tuple of Outlier
        Views and corners flagged (dropped ones too, when ``drop_outliers``).
    warnings : tuple of str
        Plausibility warnings.
    cv_scores : tuple of (model, held-out RMS px, training RMS px)
        The model selection table, empty when the model was given.
    detections : tuple of Detection
        Every input frame, as detected.
    release_object : bool
    object_points_mm : (n_corners, 3) ndarray or None
        The refined board points of ``release_object``.
    covariance : IntrinsicsCovariance or None
        The full covariance of the freed intrinsics, board poses marginalised (see
        :func:`intrinsics_covariance`).
    uncertainty_threshold_px : float
        The one-sigma projection uncertainty above which a part of the image is flagged.
    """

    camera: Camera
    board: Board
    rms_px: float
    flags: int
    model: tuple[str, ...]
    std: dict
    views: tuple[ViewResult, ...]
    rejected: tuple[tuple[str, str], ...] = ()
    outliers: tuple[Outlier, ...] = ()
    warnings: tuple[str, ...] = ()
    cv_scores: tuple[tuple[str, float, float], ...] = ()
    detections: tuple[Detection, ...] = ()
    release_object: bool = False
    object_points_mm: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    covariance: object = None
    uncertainty_threshold_px: float = 0.5

    @property
    def model_name(self) -> str:
        return model_name(self.model)

    @property
    def worst_view(self) -> ViewResult:
        return max(self.views, key=lambda v: v.rms_px)


# ------------------------------------------------------------------------ raw solve


def _solve(obj, img, size, flags, *, release_object=False, fixed_point=-1):
    import cv2

    obj32 = [np.asarray(o, np.float32).reshape(-1, 1, 3) for o in obj]
    img32 = [np.asarray(i, np.float32).reshape(-1, 1, 2) for i in img]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    if release_object:
        out = cv2.calibrateCameraROExtended(
            obj32, img32, size, int(fixed_point), None, None, flags=int(flags), criteria=crit
        )
        rms, K, dist, rvecs, tvecs, new_obj, std_int, _, _, _ = out
        new_obj = np.asarray(new_obj, float).reshape(-1, 3)
    else:
        rms, K, dist, rvecs, tvecs, std_int, _, _ = cv2.calibrateCameraExtended(
            obj32, img32, size, None, None, flags=int(flags), criteria=crit
        )
        new_obj = None
    dist = np.asarray(dist, float).ravel()
    dist = dist[:8] if flags & cv2.CALIB_RATIONAL_MODEL else dist[:5]
    rvecs = [np.asarray(r, float).ravel() for r in rvecs]
    tvecs = [np.asarray(t, float).ravel() for t in tvecs]
    return (
        float(rms),
        np.asarray(K, float),
        dist,
        rvecs,
        tvecs,
        np.asarray(std_int).ravel(),
        new_obj,
    )


def _residuals(obj, uv, K, dist, rvec, tvec) -> np.ndarray:
    import cv2

    proj, _ = cv2.projectPoints(np.asarray(obj, float).reshape(-1, 1, 3), rvec, tvec, K, dist)
    return proj.reshape(-1, 2) - np.asarray(uv, float)


def _rms(res: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(res**2, axis=1)))) if res.size else float("nan")


def _heldout_residuals(obj, uv, K, dist) -> np.ndarray:
    """Residuals of a view not in the fit: its pose fitted to the given intrinsics."""
    import cv2

    o = np.asarray(obj, float).reshape(-1, 1, 3)
    u = np.asarray(uv, float).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(o, u, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(o, u, K, dist)
    rvec, tvec = cv2.solvePnPRefineLM(o, u, K, dist, rvec, tvec)
    return _residuals(obj, uv, K, dist, rvec, tvec)


# ------------------------------------------------------------------------ model selection


def select_model(
    obj: Sequence[np.ndarray],
    img: Sequence[np.ndarray],
    image_size: tuple[int, int],
    *,
    candidates: Sequence[Sequence[str]] = MODELS,
    folds: int = 5,
    extra_flags: int = 0,
    tolerance: float = 0.005,
    rng=None,
) -> tuple[tuple[str, ...], list[tuple[str, float, float]]]:
    """Choose the distortion terms by cross-validated reprojection error.

    Views are split into ``folds`` groups (leave-one-out for fewer views); each candidate is fitted
    on the other groups and scored on the held-out views after fitting only their poses. The
    simplest candidate whose held-out RMS is within ``tolerance`` (relative) of the best wins.

    Parameters
    ----------
    obj : sequence of (N_i, 3) ndarray
        Board points of each view, mm.
    img : sequence of (N_i, 2) ndarray
        Detected corners of each view, pixels.
    image_size : (width, height)
    candidates : sequence of term tuples
        Ordered simplest first.
    folds : int
    extra_flags : int
        OpenCV flags added to every fit (e.g. ``CALIB_FIX_ASPECT_RATIO``).
    tolerance : float
    rng : None, int or numpy.random.Generator
        Shuffles the views before splitting them.

    Returns
    -------
    model : tuple of str
    table : list of (model name, held-out RMS px, training RMS px)
    """
    n = len(obj)
    if n < 4:
        raise InputError(f"model selection needs at least 4 views, got {n}")
    if len(img) != n:
        raise InputError(f"obj and img must have the same length, got {n} and {len(img)}")
    folds = min(int(folds), n)
    if folds < 2:
        raise InputError(f"folds must be >= 2, got {folds}")
    order = np.random.default_rng(rng).permutation(n)
    groups = [order[i::folds] for i in range(folds)]
    table = []
    for terms in candidates:
        flags = flags_for_model(terms) | int(extra_flags)
        sq, count = 0.0, 0
        ok = True
        for g in groups:
            train = [i for i in range(n) if i not in set(g.tolist())]
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    _, K, dist, *_ = _solve(
                        [obj[i] for i in train], [img[i] for i in train], image_size, flags
                    )
                for i in g:
                    r = _heldout_residuals(obj[i], img[i], K, dist)
                    sq += float(np.sum(r**2))
                    count += r.shape[0]
            except Exception:
                ok = False
                break
        cv_rms = float(np.sqrt(sq / count)) if ok and count else float("inf")
        if not np.isfinite(cv_rms):
            cv_rms = float("inf")
        train_rms = _solve(obj, img, image_size, flags)[0] if ok else float("inf")
        table.append((model_name(terms), cv_rms, float(train_rms)))
    scores = np.array([t[1] for t in table])
    best = float(np.min(scores))
    if not np.isfinite(best):
        raise InputError("model selection: no candidate model could be fitted")
    chosen = next(i for i, s in enumerate(scores) if s <= best * (1 + tolerance))
    return tuple(candidates[chosen]), table


# ------------------------------------------------------------------------ outliers


def find_outliers(views: Sequence[ViewResult]) -> list[Outlier]:
    """Corners far outside the residual spread, and views far above the median view.

    A corner is an outlier when its residual exceeds five robust sigmas of all residuals (and
    0.5 px); a view when the RMS of its other corners exceeds ``max(2.5 median, median + 5 MAD)``
    of those view RMS values or more than 20 % of its corners are outliers, so one bad corner
    flags the corner, not its view.
    """
    if not views:
        return []
    e_all = np.concatenate([np.linalg.norm(v.residual_px, axis=1) for v in views])
    sigma = float(np.median(e_all)) / 1.1774  # median of a 2D Gaussian's norm is 1.1774 sigma
    pthr = max(5.0 * sigma, 0.5)
    norms = [np.linalg.norm(v.residual_px, axis=1) for v in views]
    rms = np.array(
        [
            float(np.sqrt(np.mean(en[en <= pthr] ** 2))) if np.any(en <= pthr) else np.inf
            for en in norms
        ]
    )
    finite = rms[np.isfinite(rms)]
    med = float(np.median(finite)) if finite.size else 0.0
    mad = 1.4826 * float(np.median(np.abs(finite - med))) if finite.size else 0.0
    thr = max(2.5 * med, med + 5 * mad)
    out = []
    for v, r, en in zip(views, rms, norms, strict=True):
        frac = float(np.mean(en > pthr))
        if r > thr or frac > 0.2:
            why = (
                f"{r:.3f} px without outlier corners > {thr:.3f} px (median view {med:.3f} px; "
                "max(2.5 median, median + 5 MAD))"
                if r > thr
                else f"{100 * frac:.0f} % of its corners are outliers (> {pthr:.2f} px)"
            )
            out.append(Outlier(v.source, "view", f"view RMS {v.rms_px:.3f} px: {why}"))
            continue
        for j in np.nonzero(en > pthr)[0]:
            out.append(
                Outlier(
                    v.source,
                    "point",
                    f"corner {int(v.ids[j])} residual {en[j]:.2f} px > {pthr:.2f} px "
                    f"(5 robust sigma, sigma {sigma:.3f} px)",
                    int(v.ids[j]),
                )
            )
    return out


# ------------------------------------------------------------------------ plausibility


def _radial(dist: np.ndarray, r: np.ndarray) -> np.ndarray:
    k = np.zeros(8)
    k[: min(8, dist.size)] = dist[:8]
    r2 = r * r
    num = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
    den = 1 + k[5] * r2 + k[6] * r2**2 + k[7] * r2**3
    return r * num / den


def plausibility_warnings(camera: Camera, std: dict | None = None) -> list[str]:
    """Warnings about intrinsics that fit the data but are physically unlikely."""
    out = []
    w, h = camera.width, camera.height
    dx, dy = camera.cx - (w - 1) / 2, camera.cy - (h - 1) / 2
    if abs(dx) > 0.1 * w or abs(dy) > 0.1 * h:
        out.append(
            f"principal point ({camera.cx:.1f}, {camera.cy:.1f}) is "
            f"{abs(dx):.0f}, {abs(dy):.0f} px "
            f"from the image centre (more than 10 % of the image)"
        )
    ratio = camera.fx / camera.fy
    if abs(ratio - 1) > 0.05:
        out.append(f"fx/fy = {ratio:.3f}: pixels far from square (more than 5 %)")
    # Radial distortion must reach the image corners before it folds back.
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    xy = (corners - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    rho = float(np.max(np.linalg.norm(xy, axis=1)))
    r = np.linspace(0, 4 * max(rho, 1e-3), 4000)
    rd = _radial(camera.dist, r)
    inc = np.diff(rd) > 0
    stop = np.argmin(inc) if not inc.all() else len(inc)
    reach = float(np.max(rd[: stop + 1]))
    k3 = float(camera.dist[4]) if camera.dist.size > 4 else 0.0
    if reach < rho:
        out.append(
            f"radial distortion folds back inside the image (k3 = {k3:.3g}): the model cannot "
            "map the image corners; free fewer terms (model 'auto')"
        )
    elif abs(k3) > 10:
        out.append(
            f"k3 = {k3:.3g} is very large: the model may extrapolate badly outside the board"
        )
    if std:
        values = {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy}
        names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
        values.update({n: float(v) for n, v in zip(names, camera.dist, strict=False)})
        loose = [n for n, s in std.items() if n in values and values[n] != 0 and s > abs(values[n])]
        if loose:
            out.append(
                "not determined by the data (one sigma larger than the value): " + ", ".join(loose)
            )
    return out


# ------------------------------------------------------------------------ calibrate


def _std_dict(std_int: np.ndarray, terms: Sequence[str]) -> dict:
    free = {"fx", "fy", "cx", "cy"}
    for t in terms:
        free.update({"p1", "p2"} if t == "p" else {t})
    return {n: float(s) for n, s in zip(STD_NAMES, std_int, strict=False) if n in free}


def calibrate(
    detections: Sequence[Detection],
    board: Board,
    *,
    model: str | Sequence[str] = "opencv",
    extra_flags: int = 0,
    release_object: bool = False,
    drop_outliers: bool = False,
    min_views: int = 3,
    folds: int = 5,
    name: str = "camera",
    uncertainty_threshold_px: float = 0.5,
    rng=None,
) -> Calibration:
    """Calibrate a camera from board detections.

    Parameters
    ----------
    detections : sequence of Detection
        From :func:`detect_sources`; failed ones are recorded as rejected.
    board : Board
    model : str or sequence of str
        Distortion terms to free (see :func:`parse_model`), or ``'auto'`` for cross-validated
        model selection. Default ``'opencv'``: k1, k2, p1, p2, k3 (OpenCV's flags 0).
    extra_flags : int
        OpenCV flags added to the model's (e.g. ``cv2.CALIB_FIX_ASPECT_RATIO``).
    release_object : bool
        Refine the board points too (``calibrateCameraROExtended``); chessboards only.
    drop_outliers : bool
        Solve again without the outlier views and corners.
    min_views : int
        Fewer usable views raise ``ValueError``.
    folds : int
        Cross-validation folds of ``model='auto'``.
    name : str
        The camera name written to files.
    uncertainty_threshold_px : float
        A part of the central 90 % of the image where the one-sigma projection uncertainty
        exceeds this gets a warning (see :func:`uncertain_region`).
    rng : None, int or numpy.random.Generator
        For the cross-validation split.

    Returns
    -------
    Calibration

    Raises
    ------
    ValueError
        Too few usable views (naming how many and why the others failed), the board found in no
        image (likely a wrong board size), images of different sizes, a bad ``model``.
    """
    if board.kind == "charuco" and release_object:
        raise InputError("release_object: only for chessboards (every view must see every corner)")
    if int(min_views) < 2:
        raise InputError(f"min_views must be >= 2, got {min_views}")
    if not uncertainty_threshold_px > 0:
        raise InputError(f"uncertainty_threshold_px must be > 0, got {uncertainty_threshold_px}")
    dets = list(detections)
    if not dets:
        raise InputError("detections: no images given")
    usable = [d for d in dets if d.ok]
    rejected = [(d.source, d.reason) for d in dets if not d.ok]
    if not usable:
        readable = [d for d in dets if d.image_size is not None]
        if not readable:
            raise InputError(f"none of the {len(dets)} images could be read")
        hint = (
            f"; check the board size (chessboard sizes count inner corners: {board.spec})"
            if board.kind == "chessboard"
            else f"; check the board spec {board.spec}"
        )
        raise InputError(f"board not found in any of {len(readable)} readable images" + hint)
    if len(usable) < min_views:
        raise InputError(
            f"too few usable views: {len(usable)} of {len(dets)} images (need at least {min_views})"
        )
    size = usable[0].image_size
    auto = isinstance(model, str) and model.strip().lower() == "auto"
    terms = None if auto else parse_model(model)
    cv_scores: list = []
    if release_object and any(d.n != board.n_corners for d in usable):
        raise InputError("release_object: every view must see every corner")

    def gather(views: list[Detection], point_mask: dict[str, np.ndarray] | None = None):
        obj, img, ids = [], [], []
        for d in views:
            keep = (point_mask or {}).get(d.source, np.ones(d.n, bool))
            obj.append(d.object_points(board)[keep])
            img.append(d.uv_px[keep])
            ids.append(d.ids[keep])
        return obj, img, ids

    obj, img, ids = gather(usable)
    if auto:
        if len(usable) < 4:
            terms = parse_model("opencv")
            cv_scores = []
            extra_warn = ["model selection needs 4 views; used k1,k2,p1,p2,k3"]
        else:
            terms, cv_scores = select_model(
                obj, img, size, folds=folds, extra_flags=extra_flags, rng=rng
            )
            extra_warn = []
    else:
        extra_warn = []
    flags = flags_for_model(terms) | int(extra_flags)
    fixed = board.pattern_size[0] - 1

    def run(views, obj, img, ids):
        rms, K, dist, rvecs, tvecs, std_int, new_obj = _solve(
            obj, img, size, flags, release_object=release_object, fixed_point=fixed
        )
        results = []
        for d, o, u, i, rv, tv in zip(views, obj, img, ids, rvecs, tvecs, strict=True):
            oo = new_obj[i] if new_obj is not None else o
            res = _residuals(oo, u, K, dist, rv, tv)
            results.append(ViewResult(d.source, i, np.asarray(u, float), res, rv, tv, _rms(res)))
        return rms, K, dist, std_int, new_obj, results

    rms, K, dist, std_int, new_obj, views = run(usable, obj, img, ids)
    outliers = find_outliers(views)
    if drop_outliers and outliers:
        bad_views = {o.source for o in outliers if o.kind == "view"}
        kept = [d for d in usable if d.source not in bad_views]
        if len(kept) < min_views:
            raise InputError(
                f"too few usable views after dropping {len(bad_views)} outliers: {len(kept)} "
                f"(need at least {min_views})"
            )
        mask = {}
        if not release_object:
            for d in kept:
                bad_ids = {
                    o.corner_id for o in outliers if o.kind == "point" and o.source == d.source
                }
                if bad_ids:
                    mask[d.source] = ~np.isin(d.ids, list(bad_ids))
        rejected.extend((o.source, "outlier: " + o.reason) for o in outliers if o.kind == "view")
        obj, img, ids = gather(kept, mask)
        rms, K, dist, std_int, new_obj, views = run(kept, obj, img, ids)
    std = _std_dict(std_int, terms)
    camera = Camera(K, dist, size[0], size[1], name)
    warn = extra_warn + plausibility_warnings(camera, std)
    if rms > 1.0:
        warn.append(f"RMS reprojection error {rms:.2f} px is high (corners or model poor)")
    cal = Calibration(
        camera=camera,
        board=board,
        rms_px=float(rms),
        flags=int(flags),
        model=tuple(terms),
        std=std,
        views=tuple(views),
        rejected=tuple(rejected),
        outliers=tuple(outliers),
        warnings=tuple(warn),
        cv_scores=tuple(cv_scores),
        detections=tuple(dets),
        release_object=bool(release_object),
        object_points_mm=new_obj,
        uncertainty_threshold_px=float(uncertainty_threshold_px),
    )
    return _with_uncertainty(cal)


def _with_uncertainty(cal: Calibration) -> Calibration:
    """The calibration with its intrinsics covariance, and a warning for an uncertain region."""
    import dataclasses

    from ._uncertainty import intrinsics_covariance, projection_uncertainty, uncertain_region

    try:
        cov = intrinsics_covariance(cal)
    except ValueError as exc:  # fewer corner coordinates than unknowns
        return dataclasses.replace(cal, warnings=(*cal.warnings, f"no uncertainty: {exc}"))
    region = uncertain_region(projection_uncertainty(cal, covariance=cov), cal.uncertainty_threshold_px)
    warn = list(cal.warnings)
    if region.central_fraction > 0:
        warn.append("projection uncertainty: " + region.describe())
    return dataclasses.replace(cal, covariance=cov, warnings=tuple(warn))
