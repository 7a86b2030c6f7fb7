"""poseflex-classic: classical vision pipelines for image-based pose estimation of robot arms."""

from ._version import __version__

__all__ = ["__version__"]
