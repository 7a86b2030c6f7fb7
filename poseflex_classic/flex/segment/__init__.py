"""Segmentation of the flexible arm in endoscopic colour images.

Public entry points:

- :func:`segment_arm` ``(image, scene=None) -> mask``: the arm's binary mask in one frame;
- :func:`segment_image`: the same with the colour model used and the reason of an empty mask;
- :class:`ArmSegmenter`: one video, its colour model carried from frame to frame;
- :func:`arm_entry`: where the arm enters the image and how thick it is, from the scene;
- :func:`iou`, :func:`chroma`: the intersection over union of two masks, HSV-style saturation.

Modules: ``_entry`` (the scene's entry point and radii), ``_segmenter`` (the colour model and the
five steps, explained there), ``_chroma`` (colour primitives and Otsu's threshold).
"""

from ._chroma import chroma, iou, otsu_threshold
from ._entry import ArmEntry, arm_entry
from ._segmenter import ArmSegmenter, ColourModel, Segmentation, segment_arm, segment_image

_otsu = otsu_threshold  # the name the skeleton's tests know

__all__ = [
    "ArmEntry",
    "ArmSegmenter",
    "ColourModel",
    "Segmentation",
    "arm_entry",
    "chroma",
    "iou",
    "otsu_threshold",
    "segment_arm",
    "segment_image",
]
