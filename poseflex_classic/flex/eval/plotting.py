"""Plots a person would rather look at than read: frames with projected backbones, error CDFs."""

from __future__ import annotations

import numpy as np

from ...camera import project_points
from ..model.arm import arm_frames

__all__ = ["plot_error_cdf", "plot_frame", "project_backbone"]


def project_backbone(scene, pose, n: int = 120) -> np.ndarray:
    """Pixels of the backbone of ``pose``, shape ``(n, 2)`` (NaN behind the camera)."""
    s = np.linspace(0.0, scene.arm.length, n)
    P, _ = arm_frames(scene.arm, pose, s)
    return project_points(scene.camera, P, scene.T_cam_robot)


def plot_frame(scene, image, poses: dict, ax=None, title: str | None = None):
    """Show an image with the projected backbones of labelled poses (``{label: pose}``)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 4.8))
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None)
    styles = ["-", "--", ":", "-."]
    for k, (label, pose) in enumerate(poses.items()):
        if pose is None:
            continue
        uv = project_backbone(scene, pose)
        ax.plot(uv[:, 0], uv[:, 1], styles[k % 4], lw=2, label=label)
    ax.set_xlim(0, scene.camera.width - 1)
    ax.set_ylim(scene.camera.height - 1, 0)
    ax.set_axis_off()
    if poses:
        ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def plot_error_cdf(errors_deg: dict, ax=None, title: str = "", max_deg: float = 30.0):
    """Cumulative distribution of absolute errors (degrees) per method, failures never reaching 1."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 3.2))
    for label, e in errors_deg.items():
        e = np.asarray(e, dtype=float)
        counted = e[~np.isnan(e)] if e.size else e
        total = max(e.size, 1)
        x = np.sort(counted)
        y = np.arange(1, x.size + 1) / total
        ax.step(np.r_[0.0, x], np.r_[0.0, y], where="post", label=label)
    ax.set_xlim(0, max_deg)
    ax.set_ylim(0, 1)
    ax.set_xlabel("absolute error (deg)")
    ax.set_ylabel("fraction of frames")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return ax
