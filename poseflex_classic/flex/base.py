"""The flexible-arm estimator interface: a frame in, a result out.

A flexible-arm estimator is built once per scene, ``Estimator(scene, **options)``, and then
called per frame, ``estimate(frame) -> FlexResult``, or per sequence,
``estimate_sequence(frames) -> iterator of FlexResult`` (the default just loops; trackers
override it). Estimators are found by name through :mod:`poseflex_classic.estimators`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .model.arm import PCCPose

__all__ = ["FlexEstimator", "FlexFrame", "FlexResult"]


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

    def __bool__(self) -> bool:
        return self.ok

    @classmethod
    def failed(cls, status: str, cost: float = float("nan"), **extras) -> FlexResult:
        """A failed result carrying its reason."""
        return cls(None, status=status, cost=cost, extras=extras)


class FlexEstimator:
    """Base class: holds the scene; subclasses implement :meth:`estimate`."""

    name = "base"
    #: True for methods that need a sequence (a tracker); the benchmark runs them on sequences only.
    temporal = False

    def __init__(self, scene, **options) -> None:
        self.scene = scene
        self.options = options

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
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            return FlexResult.failed(f"error: {reason}"[:80])
