"""Torch, imported only when a learned model is built, trained or run.

Torch is the optional extra ``torch``; everything outside :mod:`poseflex_classic.cnn`'s training
and inference works without it. :func:`require_torch` gives a clear error with the install hint.
"""

from __future__ import annotations

__all__ = ["INSTALL_HINT", "TorchMissingError", "require_torch"]

INSTALL_HINT = "pip install 'poseflex-classic[torch]'"


class TorchMissingError(ImportError):
    """Torch is needed here and is not installed."""


def require_torch(what: str = "the CNN+MLP baseline"):
    """The ``torch`` module, or :class:`TorchMissingError` naming ``what`` and the install hint."""
    try:
        import torch
    except ImportError as exc:
        raise TorchMissingError(f"{what} needs torch, which is not installed: {INSTALL_HINT}") from exc
    return torch
