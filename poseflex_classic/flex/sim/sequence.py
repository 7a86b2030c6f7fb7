"""Simulated video sequences of the flexible arm with occlusion events (``simulate flex --sequence T``).

A trajectory is smooth and continuous: every parameter is a centre plus a sum of a few
low-frequency sinusoids (0.05-0.5 Hz) and the roll also turns at a constant rate, so joint speeds
stay at about 0.1-1.5 rad/s at 30 fps, within the joint limits; the roll is generated
continuous (never wrapped) and written canonical in ``poses.csv`` like every pose file.

Events, in bursts as flushing and bubbles come and go (labels in ``events.csv``):

- ``lost``: the whole frame is lost (the view is washed out, the mask is empty);
- ``occluded``: parts of the arm are hidden (the ``occlusion`` corruption);
- ``blur``: rotational motion blur of the scope (the ``blur`` corruption);
- ``clear``: nothing.

Everything is drawn from ``np.random.SeedSequence([seed, ...])`` children, so the same seed gives
the same bytes.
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
from .simulate import SimFrame

__all__ = [
    "EVENTS",
    "SequencePlan",
    "plan_sequence",
    "sample_events",
    "sample_trajectory",
    "simulate_sequence",
    "write_sequence",
]

EVENTS = ("clear", "lost", "occluded", "blur")


def _sinusoids(t, amplitude, rng, k: int = 3, f_range=(0.05, 0.5)) -> np.ndarray:
    """Sum of ``k`` sinusoids with random frequencies and phases, total amplitude ``amplitude``."""
    f = rng.uniform(*f_range, k)
    ph = rng.uniform(0, 2 * np.pi, k)
    w = rng.uniform(0.3, 1.0, k)
    w = amplitude * w / w.sum()
    return np.sum(w[:, None] * np.sin(2 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)


def sample_trajectory(T: int, n_segments: int = 2, *, fps: float = 30.0, rng=None) -> np.ndarray:
    """A smooth pose trajectory, shape ``(T, n_segments + 2)``, roll continuous (not wrapped).

    First bend in about [0.2, 1.1] rad, later bends in [-0.8, 0.8], yaw in [-0.3, 0.3], roll
    from a random start turning at up to 0.8 rad/s plus a sinusoidal swing of 1 rad.

    Examples
    --------
    >>> q = sample_trajectory(90, rng=0)
    >>> q.shape, bool(np.abs(np.diff(q, axis=0)).max() < 0.1)
    ((90, 4), True)
    """
    if T < 1:
        raise ValueError(f"T must be >= 1, got {T}")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    rng = np.random.default_rng(rng)
    t = np.arange(T) / fps
    q = np.zeros((T, n_segments + 2))
    q[:, 0] = 0.65 + _sinusoids(t, 0.42, rng)
    for j in range(1, n_segments):
        c = rng.uniform(-0.3, 0.3)
        q[:, j] = c + _sinusoids(t, 0.8 - abs(c), rng)
    q[:, -2] = _sinusoids(t, 0.28, rng)
    q[:, -1] = rng.uniform(-np.pi, np.pi) + rng.uniform(-0.8, 0.8) * t + _sinusoids(t, 1.0, rng)
    return q


def sample_events(T: int, *, lost: float = 0.10, partial: float = 0.20, blur: float = 0.10, rng=None) -> np.ndarray:
    """Event label per frame (see :data:`EVENTS`), shape ``(T,)``: exact fractions, in bursts.

    Lost frames come in runs of 1-4 frames, partial occlusions in runs of 2-8, blur in runs of 1-3.

    Examples
    --------
    >>> e = sample_events(100, rng=0)
    >>> [int(np.sum(e == k)) for k in ("lost", "occluded", "blur")]
    [10, 20, 10]
    """
    for name, v in (("lost", lost), ("partial", partial), ("blur", blur)):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    if lost + partial + blur > 1.0:
        raise ValueError(f"lost + partial + blur must be <= 1, got {lost + partial + blur}")
    rng = np.random.default_rng(rng)
    ev = np.full(T, "clear", dtype=object)
    for label, frac, runs in (("lost", lost, (1, 4)), ("occluded", partial, (2, 8)), ("blur", blur, (1, 3))):
        k = round(frac * T)
        while k > 0:
            free = np.flatnonzero(ev == "clear")
            start = free[rng.integers(free.size)]
            L = int(rng.integers(runs[0], runs[1] + 1))
            for i in range(start, min(start + L, T)):
                if k == 0 or ev[i] != "clear":
                    break
                ev[i] = label
                k -= 1
    return ev.astype(str)


@dataclass(frozen=True, eq=False)
class SequencePlan:
    """What a sequence will show: ``poses`` (T, n + 2) continuous, ``events`` (T,) labels, ``fps``."""

    poses: np.ndarray
    events: np.ndarray
    fps: float = 30.0


def plan_sequence(
    T: int,
    n_segments: int = 2,
    *,
    seed: int = 0,
    fps: float = 30.0,
    lost: float = 0.10,
    partial: float = 0.20,
    blur: float = 0.10,
) -> SequencePlan:
    """Trajectory and events of a simulated sequence, from ``seed``."""
    traj_ss, ev_ss = np.random.SeedSequence([seed, 2]).spawn(2)
    poses = sample_trajectory(T, n_segments, fps=fps, rng=np.random.default_rng(traj_ss))
    events = sample_events(T, lost=lost, partial=partial, blur=blur, rng=np.random.default_rng(ev_ss))
    return SequencePlan(poses, events, float(fps))


def _washout(image, rng) -> np.ndarray:
    """A lost frame: the view washed out by flushing water."""
    img = image.astype(np.float32) / 255.0
    a = rng.uniform(0.85, 0.97)
    img = (1 - a) * img + a * np.array([0.86, 0.89, 0.92], np.float32)
    img += rng.normal(0.0, 0.01, img.shape)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def simulate_sequence(
    scene: Scene | None = None,
    plan: SequencePlan | None = None,
    *,
    T: int = 90,
    seed: int = 0,
    occlusion_strength: float = 0.6,
    blur_strength: float = 0.5,
    corrupt: str | None = None,
) -> Iterator[SimFrame]:
    """Render a sequence (``plan`` or one planned from ``seed``); frames named ``00000``, ...

    ``corrupt`` (as for :func:`~poseflex_classic.flex.sim.simulate.simulate_frames`) is applied to every
    frame, after the event's own corruption. A ``SimFrame``'s pose is canonical.
    """
    scene = scene or default_scene()
    plan = plan or plan_sequence(T, scene.arm.n_segments, seed=seed)
    extra = parse_corruptions(corrupt)
    seeds = np.random.SeedSequence([seed, 3]).spawn(len(plan.poses))
    for i, (q, ev, fs) in enumerate(zip(plan.poses, plan.events, seeds, strict=True)):
        rng = np.random.default_rng(fs)
        qc = canonical_array(q)
        f = render_frame(scene, qc, rng)
        image, mask = f.image, f.mask
        kinds = {"occluded": [("occlusion", occlusion_strength)], "blur": [("blur", blur_strength)]}.get(ev, [])
        if kinds + extra:
            image, mask = corrupt_frame(f, kinds + extra, rng, camera=scene.camera)
        if ev == "lost":
            image, mask = _washout(image, rng), np.zeros_like(f.mask)
        yield SimFrame(f"{i:05d}", PCCPose.from_array(qc), image, mask, f.mask, f.depth)


def write_sequence(
    out,
    scene: Scene | None = None,
    *,
    T: int = 90,
    seed: int = 0,
    fps: float = 30.0,
    lost: float = 0.10,
    partial: float = 0.20,
    blur: float = 0.10,
    corrupt: str | None = None,
    progress: bool = False,
) -> Path:
    """Write a simulated sequence as a SPEC dataset folder plus ``events.csv``; returns its path."""
    from tqdm import tqdm

    out = Path(out)
    scene = scene or default_scene()
    plan = plan_sequence(T, scene.arm.n_segments, seed=seed, fps=fps, lost=lost, partial=partial, blur=blur)
    for sub in ("masks", "images", "depth", "masks_clean"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    prov = {
        "written_by": f"poseflex-classic {__version__}",
        "simulate": f"sequence T={T} fps={fps:g} seed={seed} lost={lost:g} partial={partial:g} "
        f"blur={blur:g} corrupt={corrupt or 'none'}",
        "date": None,  # same seed, same bytes
    }
    write_scene(out / "scene.yaml", scene, provenance=prov)
    names, poses = [], []
    frames = simulate_sequence(scene, plan, seed=seed, corrupt=corrupt)
    for f in tqdm(frames, total=T, desc="simulate sequence", unit="frame", disable=not progress):
        cv2.imwrite(str(out / "masks" / f"{f.name}.png"), f.mask.astype(np.uint8) * 255)
        cv2.imwrite(str(out / "images" / f"{f.name}.png"), f.image[..., ::-1])
        depth = np.clip(np.round(f.depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(out / "depth" / f"{f.name}.png"), depth)
        cv2.imwrite(str(out / "masks_clean" / f"{f.name}.png"), f.clean_mask.astype(np.uint8) * 255)
        names.append(f.name)
        poses.append(f.pose)
    write_pose_csv(out / "poses.csv", names, poses, n_segments=scene.arm.n_segments, estimate=False)
    lines = ["frame,event"] + [f"{n},{e}" for n, e in zip(names, plan.events, strict=True)]
    (out / "events.csv").write_text("\n".join(lines) + "\n")
    return out
