"""Training data for the CNN+MLP baseline: class windows, the crop, and rendered image sets.

Class window
    Joint ``j``'s angle is classified into ``n`` bins of ``step`` degrees over a window tied to the
    joint's range: centred on the middle of ``[q_min_j, q_max_j]`` and as wide as the range,
    widened to at least 180 degrees and rounded up to a whole number of steps. For the default arm
    (ranges 180, 130 and 160 degrees) and 15-degree steps that is the paper's 12 classes for every
    joint; 20, 10, 5 degrees give 9, 18, 36 classes. Angles outside the window fall in the end bins.

Crop
    The arm fills a small part of the 1280x960 frame, so each image is cropped to a fixed square
    around where the arm moves (found once from the training images: pixels far from the median
    image, padded by 10 %) and resized to 128x128 (``cv2.INTER_AREA``). The crop is stored with the
    weights and applied unchanged at estimation. A grey image is replicated to the network's three
    channels; a colour image is taken as BGR (OpenCV's order) and converted to RGB.

Images
    :func:`render_training_set` renders poses with the marker simulator, a ``markers_fraction`` of
    them with the markers visible and the rest with them hidden (the paper found the markers did
    not matter to the network), all through ``rng``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .model import INPUT_SIZE

__all__ = [
    "ClassWindow",
    "class_windows",
    "find_crop",
    "load_datasets",
    "preprocess",
    "render_training_set",
]


@dataclass(frozen=True)
class ClassWindow:
    """Bins of one joint: ``n_classes`` bins of ``step`` radians from ``lo`` (radians).

    Examples
    --------
    >>> w = ClassWindow(lo=np.deg2rad(-90.0), step=np.deg2rad(15.0), n_classes=12)
    >>> w.classify(np.deg2rad([-90.0, -76.0, 0.0, 89.9, 120.0])).tolist()
    [0, 0, 6, 11, 11]
    >>> round(float(np.rad2deg(w.centres()[0])), 1)
    -82.5
    """

    lo: float
    step: float
    n_classes: int

    @property
    def width(self) -> float:
        return self.step * self.n_classes

    def classify(self, q) -> np.ndarray:
        """Class index of each angle ``q`` (radians), clipped to the window."""
        k = np.floor((np.asarray(q, dtype=float) - self.lo) / self.step).astype(np.int64)
        return np.clip(k, 0, self.n_classes - 1)

    def centres(self) -> np.ndarray:
        """Bin centres, radians, ``(n_classes,)``."""
        return self.lo + (np.arange(self.n_classes) + 0.5) * self.step

    def normalise(self, q) -> np.ndarray:
        """``(q - lo) / width``: the MLP's regression target."""
        return (np.asarray(q, dtype=float) - self.lo) / self.width

    def denormalise(self, y) -> np.ndarray:
        return self.lo + np.asarray(y, dtype=float) * self.width

    def as_dict(self) -> dict:
        return {"lo": float(self.lo), "step": float(self.step), "n_classes": int(self.n_classes)}


def class_windows(q_min, q_max, step_deg: float = 15.0, min_width_deg: float = 180.0):
    """One :class:`ClassWindow` per joint, tied to the joint ranges (see the module docstring).

    Examples
    --------
    >>> from poseflex_classic.markers import default_robot
    >>> r = default_robot()
    >>> [w.n_classes for w in class_windows(r.q_min, r.q_max, 15.0)]
    [12, 12, 12]
    >>> [w.n_classes for w in class_windows(r.q_min, r.q_max, 5.0)]
    [36, 36, 36]
    """
    if not step_deg > 0:
        raise ValueError(f"step_deg must be > 0, got {step_deg}")
    lo, hi = np.asarray(q_min, dtype=float), np.asarray(q_max, dtype=float)
    step = math.radians(step_deg)
    out = []
    for a, b in zip(lo, hi, strict=True):
        width = max(b - a, math.radians(min_width_deg))
        n = max(2, math.ceil(width / step - 1e-9))
        centre = (a + b) / 2
        out.append(ClassWindow(centre - n * step / 2, step, n))
    return out


def find_crop(
    images: Sequence[np.ndarray],
    *,
    threshold: float = 40.0,
    min_share: float = 0.02,
    pad: float = 0.1,
    max_frames: int = 200,
):
    """A square ``(u0, v0, side)`` px covering where the images differ from their median.

    The camera is fixed, so the median of many frames is the background plus the base; a pixel
    more than ``threshold`` grey levels from it (after a small blur) in at least ``min_share`` of
    the frames (so background texture and noise do not count) is the arm somewhere. The box of
    those pixels is padded by ``pad`` of its size, made square and kept inside the image. At most
    ``max_frames`` evenly spaced frames are used (each costs 5 MB as float here).
    """
    if len(images) < 3:
        raise ValueError(f"images: need at least 3 frames to find the crop, got {len(images)}")
    pick = np.unique(np.linspace(0, len(images) - 1, min(len(images), max(3, int(max_frames)))).round().astype(int))
    g = np.stack([_grey(images[k]) for k in pick]).astype(np.float32)
    h, w = g.shape[1:]
    small = [cv2.GaussianBlur(x, (0, 0), 2.0) for x in g]
    med = np.median(small, axis=0)
    moving = np.mean(np.abs(np.stack(small) - med) > threshold, axis=0) >= min_share
    ys, xs = np.nonzero(moving)
    if xs.size == 0:
        side = min(h, w)
        return (w - side) // 2, (h - side) // 2, side
    u0, u1, v0, v1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = int(np.ceil(max(u1 - u0, v1 - v0) * (1 + 2 * pad)))
    side = min(side, h, w)
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    u0 = int(np.clip(round(cu - side / 2), 0, w - side))
    v0 = int(np.clip(round(cv - side / 2), 0, h - side))
    return u0, v0, side


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def preprocess(image: np.ndarray, crop) -> np.ndarray:
    """Crop, resize to 128x128 and make three channels: ``(128, 128, 3)`` uint8 (RGB)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, 3) uint8, got {image.shape} {image.dtype}")
    u0, v0, side = (int(c) for c in crop)
    patch = image[v0 : v0 + side, u0 : u0 + side]
    if patch.shape[0] != side or patch.shape[1] != side:
        raise ValueError(f"crop {crop} does not fit in an image of {image.shape[1]}x{image.shape[0]}")
    patch = cv2.resize(patch, (INPUT_SIZE, INPUT_SIZE), interpolation=cv2.INTER_AREA)
    if patch.ndim == 2:
        return np.repeat(patch[:, :, None], 3, axis=2)
    return cv2.cvtColor(patch, cv2.COLOR_BGR2RGB)


def render_training_set(
    robot,
    n: int,
    *,
    rng=None,
    markers_fraction: float = 0.5,
    experiment: str = "random",
    supersample: int = 1,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.6,
    progress: bool = False,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Render ``n`` full-size frames of ``robot`` (which must carry ``T_cam_base``).

    Returns the images (a list of ``(H, W)`` uint8) and their joint angles ``(n, n_joints)``
    radians; a ``markers_fraction`` of the frames show the markers.
    """
    from ..markers.dataset import trajectory
    from ..markers.render import MarkerRenderer

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0.0 <= markers_fraction <= 1.0:
        raise ValueError(f"markers_fraction must be in [0, 1], got {markers_fraction}")
    rng = np.random.default_rng(rng)
    renderer = MarkerRenderer(robot, supersample=supersample)
    q = np.clip(trajectory(experiment, n, rng=rng), robot.q_min, robot.q_max)
    show = rng.random(n) < markers_fraction
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="render training frames", unit="frame", leave=False)
    images = [
        renderer.render(q[k], rng=rng, noise_sigma=noise_sigma, blur_sigma=blur_sigma, markers=bool(show[k]))
        for k in it
    ]
    return images, q


def load_datasets(folders: Sequence) -> tuple[list[np.ndarray], np.ndarray, list]:
    """Images, joint angles ``(N, n)`` and the robot of one or more ``simulate markers`` folders.

    Every folder needs ``joints.csv``; the robots must have the same camera size and joint count.
    """
    from ..markers.dataset import read_joints_csv
    from ..markers.robot import read_robot

    if not folders:
        raise ValueError("data: give at least one dataset folder")
    images, qs, robot = [], [], None
    for folder in folders:
        folder = Path(folder)
        r = read_robot(folder)
        if robot is not None and (r.camera.size != robot.camera.size or r.n_joints != robot.n_joints):
            raise ValueError(f"{folder}: its camera or joint count differs from {folders[0]}")
        robot = robot or r
        if not (folder / "joints.csv").exists():
            raise ValueError(f"{folder}: no joints.csv (training needs ground truth)")
        names, q = read_joints_csv(folder / "joints.csv")
        for name in names:
            path = folder / "images" / f"{name}.png"
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{path}: cannot read the image")
            images.append(img)
        qs.append(q)
    return images, np.concatenate(qs), robot
