"""One interface and one registry for every estimator.

A flexible-arm estimator is built once per scene, ``Estimator(scene, **options)``, and then
called per frame, ``estimate(frame) -> FlexResult``, or per sequence,
``estimate_sequence(frames) -> iterator of FlexResult`` (the default just loops; trackers
override it). The CLI, the benchmark and the notebooks only ever go through :func:`get_flex`,
so a new method needs one line in ``FLEX_METHODS`` and nothing else.

Marker (serial-arm) methods use their own table, ``MARKER_METHODS``, with the same rules.
"""

from __future__ import annotations

import importlib

from .flex.base import FlexEstimator, FlexFrame, FlexResult, OptionError

__all__ = [
    "FLEX_METHODS",
    "MARKER_METHODS",
    "FlexEstimator",
    "FlexFrame",
    "FlexResult",
    "OptionError",
    "available",
    "get_flex",
    "get_markers",
    "make_flex",
    "register",
]

# name -> "module:Class"; imported only when asked for, so the CLI stays light.
FLEX_METHODS: dict[str, str] = {
    "skeleton": "poseflex_classic.flex.skeleton.estimator:SkeletonEstimator",
    "fit": "poseflex_classic.flex.fit.estimator:SilhouetteFitEstimator",
    "track": "poseflex_classic.flex.track.estimator:TrackingEstimator",
}
MARKER_METHODS: dict[str, str] = {
    "chain": "poseflex_classic.markers.estimator:ChainEstimator",
    "per-marker": "poseflex_classic.markers.estimator:PerMarkerEstimator",
    "cnn": "poseflex_classic.cnn.estimator:CNNEstimator",  # needs torch and --weights
}
_TABLES = {"flex": FLEX_METHODS, "markers": MARKER_METHODS}


def register(kind: str, name: str, target: str | type) -> None:
    """Add an estimator: ``target`` is a class or a ``"module:Class"`` string."""
    if kind not in _TABLES:
        raise ValueError(f"kind must be one of {sorted(_TABLES)}, got {kind!r}")
    _TABLES[kind][name] = target


def available(kind: str = "flex") -> list[str]:
    """Names of the registered estimators of a kind, in registration order."""
    if kind not in _TABLES:
        raise ValueError(f"kind must be one of {sorted(_TABLES)}, got {kind!r}")
    return list(_TABLES[kind])


def _resolve(kind: str, name: str):
    table = _TABLES[kind]
    if name not in table:
        known = ", ".join(table) or "none registered"
        raise OptionError(f"unknown {kind} method {name!r} (known: {known})")
    target = table[name]
    if isinstance(target, str):
        module, _, attr = target.partition(":")
        target = getattr(importlib.import_module(module), attr)
    return target


def get_flex(name: str):
    """The flexible-arm estimator class registered as ``name``."""
    return _resolve("flex", name)


def make_flex(name: str, scene, **options):
    """The flexible-arm estimator ``name`` built for ``scene``; an unknown option is an
    :class:`~poseflex_classic.flex.base.OptionError` naming it."""
    cls = get_flex(name)
    cls.check_options(options)
    return cls(scene, **options)


def get_markers(name: str):
    """The serial-arm (marker) estimator class registered as ``name``."""
    return _resolve("markers", name)
