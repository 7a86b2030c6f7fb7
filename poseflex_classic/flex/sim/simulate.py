"""Synthetic flexible-arm datasets with ground truth (``poseflex simulate flex``).

Groups follow the flexible-arm paper:

- ``G1``: only the roll moves, ``delta ~ U(-pi, pi]``; bends and yaw stay at the home pose
  (bends 0.6, 0.45, 0.3, ... rad, yaw 0.1 rad);
- ``G2``: yaw and roll move, ``gamma ~ U(-0.3, 0.3)``; bends at home;
- ``G3``: all four move: ``theta_1 ~ U(0.1, 1.2)``, later bends ``~ U(-1.0, 1.0)``, yaw and roll
  as in G2.

Poses are written in canonical form. Every frame draws from its own child of
``np.random.SeedSequence(seed)``, so the same seed gives the same bytes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..._version import __version__
from ..io.dataset import DEPTH_SCALE, write_pose_csv
from ..model.arm import PCCPose, canonical_array
from ..model.scene import Scene, default_scene, write_scene
from .corrupt import corrupt_frame, parse_corruptions
from .render import render_frame

__all__ = ["GROUPS", "SimFrame", "sample_poses", "simulate_frames", "write_dataset"]

GROUPS = ("G1", "G2", "G3")
HOME_YAW = 0.1
YAW_RANGE = 0.3
BEND1_RANGE = (0.1, 1.2)
BEND_RANGE = 1.0


def home_bends(n: int) -> np.ndarray:
    """The home pose's bends: 0.6, 0.45, 0.3, ... rad."""
    return np.maximum(np.round(0.6 - 0.15 * np.arange(n), 6), 0.15)


def sample_poses(group: str, n: int, n_segments: int = 2, rng=None) -> np.ndarray:
    """Canonical poses of a group, shape ``(n, n_segments + 2)``.

    Examples
    --------
    >>> q = sample_poses("G1", 3, rng=0)
    >>> q[:, :3].tolist()
    [[0.6, 0.45, 0.1], [0.6, 0.45, 0.1], [0.6, 0.45, 0.1]]
    """
    if group not in GROUPS:
        raise ValueError(f"group must be one of {', '.join(GROUPS)}, got {group!r}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(rng)
    q = np.zeros((n, n_segments + 2))
    q[:, :n_segments] = home_bends(n_segments)
    q[:, -2] = HOME_YAW
    q[:, -1] = rng.uniform(-np.pi, np.pi, n)
    if group in ("G2", "G3"):
        q[:, -2] = rng.uniform(-YAW_RANGE, YAW_RANGE, n)
    if group == "G3":
        q[:, 0] = rng.uniform(*BEND1_RANGE, n)
        if n_segments > 1:
            q[:, 1:n_segments] = rng.uniform(-BEND_RANGE, BEND_RANGE, (n, n_segments - 1))
    return canonical_array(q)


@dataclass(frozen=True, eq=False)
class SimFrame:
    """A simulated frame: name, true pose, observed image and mask, clean mask, depth."""

    name: str
    pose: PCCPose
    image: np.ndarray
    mask: np.ndarray
    clean_mask: np.ndarray
    depth: np.ndarray


def simulate_frames(
    scene: Scene | None = None,
    *,
    group: str = "G3",
    n: int = 20,
    seed: int = 0,
    corrupt: str | list | None = None,
    poses: np.ndarray | None = None,
) -> Iterator[SimFrame]:
    """Render frames of a group (or given ``poses``), applying corruptions.

    Parameters
    ----------
    scene : Scene, optional
        The default endoscope scene when None.
    group : {'G1', 'G2', 'G3'}
    n : int
        Number of frames (ignored when ``poses`` is given).
    seed : int
    corrupt : str or list of (kind, strength), optional
        For example ``"occlusion:0.5,blur"``.
    poses : (N, n + 2) array_like, optional
    """
    scene = scene or default_scene()
    corruptions = parse_corruptions(corrupt) if isinstance(corrupt, str) or corrupt is None else list(corrupt)
    ss = np.random.SeedSequence(seed)
    pose_seed, frame_seeds = ss.spawn(1)[0], None
    if poses is None:
        poses = sample_poses(group, n, scene.arm.n_segments, np.random.default_rng(pose_seed))
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    frame_seeds = np.random.SeedSequence([seed, 1]).spawn(len(poses))
    for i, (q, fs) in enumerate(zip(poses, frame_seeds, strict=True)):
        rng = np.random.default_rng(fs)
        f = render_frame(scene, q, rng)
        image, mask = f.image, f.mask
        if corruptions:
            image, mask = corrupt_frame(f, corruptions, rng, camera=scene.camera)
        yield SimFrame(f"{i:05d}", PCCPose.from_array(q), image, mask, f.mask, f.depth)


def write_dataset(
    out,
    scene: Scene | None = None,
    *,
    group: str = "G3",
    n: int = 20,
    seed: int = 0,
    corrupt: str | None = None,
    progress: bool = False,
) -> Path:
    """Write a SPEC flexible-arm dataset folder; returns its path."""
    from tqdm import tqdm

    out = Path(out)
    scene = scene or default_scene()
    corruptions = parse_corruptions(corrupt)
    for sub in ("masks", "images", "depth") + (("masks_clean",) if corruptions else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)
    prov = {
        "written_by": f"poseflex-classic {__version__}",
        "simulate": f"group={group} n={n} seed={seed} corrupt={corrupt or 'none'}",
        "date": None,  # same seed, same bytes
    }
    write_scene(out / "scene.yaml", scene, provenance=prov)
    names, poses = [], []
    frames = simulate_frames(scene, group=group, n=n, seed=seed, corrupt=corruptions)
    for f in tqdm(frames, total=n, desc=f"simulate {group}", unit="frame", disable=not progress):
        cv2.imwrite(str(out / "masks" / f"{f.name}.png"), f.mask.astype(np.uint8) * 255)
        cv2.imwrite(str(out / "images" / f"{f.name}.png"), f.image[..., ::-1])
        depth = np.clip(np.round(f.depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{f.name}.png"), depth)
        if corruptions:
            cv2.imwrite(str(out / "masks_clean" / f"{f.name}.png"), f.clean_mask.astype(np.uint8) * 255)
        names.append(f.name)
        poses.append(f.pose)
    write_pose_csv(out / "poses.csv", names, poses, n_segments=scene.arm.n_segments, estimate=False)
    return out
