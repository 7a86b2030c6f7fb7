"""The flexible-arm estimator interface: a frame in, a result out.

A flexible-arm estimator is built once per scene, ``Estimator(scene, **options)``, and then
called per frame, ``estimate(frame) -> FlexResult``, or per sequence,
``estimate_sequence(frames) -> iterator of FlexResult`` (the default just loops; trackers
override it). Estimators are found by name through :mod:`poseflex_classic.estimators`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ..errors import OptionError
from .model.arm import PCCPose

__all__ = [
    "EMPTY_MASK",
    "NO_ARM",
    "OK",
    "POOR_FIT",
    "PREDICTED",
    "UNCERTAIN",
    "FlexEstimator",
    "FlexFrame",
    "FlexResult",
    "OptionError",
    "bad_frame",
    "observed_mask",
    "solver_failed",
]

# The status vocabulary of SPEC section 5: the same problem has the same name in every method.
OK = "ok"  #: every parameter is determined by the image
UNCERTAIN = "uncertain"  #: some parameter is not; its value is a guess with a wide sigma
POOR_FIT = "poor-fit"  #: the pose's own render disagrees with the mask beyond its noise model
PREDICTED = "predicted"  #: a temporal method's prediction where no measurement was usable
EMPTY_MASK = "empty-mask"  #: the mask (or the segmentation) has no robot pixel
NO_ARM = "no-arm"  #: robot pixels, but too few or too short to be the arm


def bad_frame(name: str, problem: str) -> str:
    """The status of a frame that cannot be read or does not fit the scene.

    >>> bad_frame("0007", "mask is 320x240, camera is 640x480")
    'bad-frame: 0007: mask is 320x240, camera is 640x480'
    """
    return f"bad-frame: {name}: {problem}"


def solver_failed(reason: str) -> str:
    """The status of a frame whose solver found no pose, with its reason (one line, short).

    >>> solver_failed("non-finite")
    'solver: non-finite'
    """
    text = str(reason).strip().splitlines()
    return f"solver: {text[0] if text else 'failed'}"[:80]




@dataclass(frozen=True, eq=False)
class FlexFrame:
    """One observation of the flexible arm.

    Parameters
    ----------
    name : str
        The frame's stem, as in the dataset.
    mask : (H, W) bool ndarray, optional
        The robot mask (True on the robot).
    image : (H, W, 3) uint8 ndarray, optional
        The colour image (RGB).
    error : str, optional
        Why the frame could not be loaded; estimators return a failed result with it.
    """

    name: str
    mask: np.ndarray | None = None
    image: np.ndarray | None = None
    error: str | None = None


@dataclass(frozen=True, eq=False)
class FlexResult:
    """What every flexible-arm estimator returns for one frame.

    ``pose`` is canonical (SPEC section 3) or None when the frame failed; ``std`` holds the
    one-sigma of ``pose.as_array()`` where the method gives one; ``status`` is ``"ok"`` or a short
    reason; ``extras`` carries method-specific results for plots (curves, residuals, ...).
    """

    pose: PCCPose | None
    status: str = "ok"
    cost: float = float("nan")
    std: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the estimate is usable (status ``ok`` or a tracker's ``predicted``)."""
        return self.pose is not None and self.status in ("ok", "predicted")

    @property
    def has_pose(self) -> bool:
        """True when the row carries values (SPEC section 5): any result with a pose, even an
        ``uncertain`` or ``poor-fit`` one; False only for failures (no pose at all)."""
        return self.pose is not None

    def __bool__(self) -> bool:
        return self.ok

    @classmethod
    def failed(cls, status: str, cost: float = float("nan"), **extras) -> FlexResult:
        """A failed result carrying its reason."""
        return cls(None, status=status, cost=cost, extras=extras)


def observed_mask(frame: FlexFrame, camera, *, segment: bool = False, min_area_px: float = 0.0, scene=None):
    """The frame's robot mask checked against the camera, or the failed result that says why.

    The one input check of every flexible-arm estimator (SPEC section 5 statuses).

    Parameters
    ----------
    frame : FlexFrame
    camera : Camera
        The scene's camera; the mask must have its image size.
    segment : bool
        Segment ``frame.image`` when the frame has no mask.
    min_area_px : float
        Fewer robot pixels than this is ``no-arm``.
    scene : Scene, optional
        Given to the segmenter: where the arm enters the image and how thick it is there.

    Returns
    -------
    (H, W) bool ndarray or FlexResult
        The mask, or a failed result (``bad-frame: ...``, ``empty-mask``, ``no-arm``).
    """
    if frame.error:
        return FlexResult.failed(frame.error)
    if frame.mask is not None:
        mask = np.asarray(frame.mask)
    elif segment and frame.image is not None:
        from .segment import segment_arm

        mask = segment_arm(frame.image, scene)
    else:
        return FlexResult.failed(bad_frame(frame.name, "no mask" + (" or image" if segment else "")))
    if mask.shape[:2] != tuple(camera.shape):
        h, w = mask.shape[:2]
        return FlexResult.failed(
            bad_frame(frame.name, f"mask is {w}x{h}, camera is {camera.shape[1]}x{camera.shape[0]}")
        )
    mask = mask.astype(bool, copy=False)
    area = int(np.count_nonzero(mask))
    if area == 0:
        return FlexResult.failed(EMPTY_MASK)
    if area < min_area_px:
        return FlexResult.failed(NO_ARM)
    return mask


class FlexEstimator:
    """Base class: holds the scene and the checked options; subclasses implement :meth:`estimate`.

    A subclass lists every option it takes, with its default, in ``DEFAULTS``; the constructor
    rejects any other name (:class:`OptionError`, a ``ValueError``) and ``self.options`` holds the
    defaults updated by the caller's values.
    """

    name = "base"
    #: True for methods that need a sequence (a tracker); the benchmark runs them on sequences only.
    temporal = False
    #: option name -> default value
    DEFAULTS: ClassVar[dict] = {}

    def __init__(self, scene, **options) -> None:
        self.check_options(options)
        self.scene = scene
        self.options = {**self.DEFAULTS, **options}

    @classmethod
    def option_names(cls) -> frozenset[str]:
        """Every option the method takes: ``DEFAULTS``' keys, or its constructor's keywords."""
        if cls.DEFAULTS:
            return frozenset(cls.DEFAULTS)
        import inspect

        params = inspect.signature(cls.__init__).parameters.values()
        kinds = (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        return frozenset(p.name for p in params if p.kind in kinds) - {"self", "scene"}

    @classmethod
    def check_options(cls, options) -> None:
        """Raise :class:`OptionError` naming any option the method does not take."""
        known = cls.option_names()
        unknown = sorted(set(options) - known)
        if unknown:
            raise OptionError(
                f"method {cls.name!r} has no option {', '.join(map(repr, unknown))} "
                f"(its options: {', '.join(sorted(known)) or 'none'})"
            )

    def estimate(self, frame: FlexFrame) -> FlexResult:  # pragma: no cover - interface
        raise NotImplementedError

    def estimate_sequence(self, frames: Iterable[FlexFrame]) -> Iterator[FlexResult]:
        """Per-frame estimates; a frame that raises becomes a failed result, never a lost row."""
        for frame in frames:
            yield self.safe_estimate(frame)

    def safe_estimate(self, frame: FlexFrame) -> FlexResult:
        if frame.error:
            return FlexResult.failed(frame.error)
        try:
            return self.estimate(frame)
        except (ValueError, ArithmeticError, RuntimeError) as exc:  # a bad frame, not a bug
            return FlexResult.failed(solver_failed(str(exc) or type(exc).__name__))
