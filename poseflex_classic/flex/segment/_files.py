"""``poseflex segment``: segment a dataset's images or a video into a dataset of masks.

The output is a SPEC flexible-arm dataset (section 5) that any method reads: ``masks/<frame>.png``
(8-bit, 0 background, 255 robot), ``scene.yaml`` and ``camera.yaml``, ``poses.csv`` copied where
the input has one, and ``segment.csv`` with one row per frame, ``frame,status,area_px``: the
status is ``ok``, ``no-arm`` (an empty mask is written: the frame shows no arm) or
``bad-frame: <frame>: <problem>`` (unreadable, or not the camera's size: no mask is written).
So a segmentation can be looked at, corrected by hand and fed to any method.

A dataset's frames are segmented one by one (as an estimator given ``images/`` would); a video's
frames share a colour model carried from frame to frame (:class:`ArmSegmenter`).
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..._version import __version__
from ...errors import InputError
from ..base import NO_ARM, OK, bad_frame
from ._entry import arm_entry
from ._segmenter import ArmSegmenter, segment_image

__all__ = ["SegmentedFrame", "segment_to_folder"]


@dataclass(frozen=True)
class SegmentedFrame:
    """One output row: the frame's name, its status and its mask's area (px)."""

    frame: str
    status: str
    area_px: int


def _dataset_frames(root: Path, scene):
    from ..io.dataset import _IMAGE_EXT, load_image_file

    images = root / "images"
    if not images.is_dir():
        raise InputError(f"{root}: no images/ folder to segment")
    paths = {}
    for p in sorted(images.iterdir()):
        if p.suffix.lower() in _IMAGE_EXT:
            paths.setdefault(p.stem, p)
    if not paths:
        raise InputError(f"{root}: no images in images/")
    for name in sorted(paths):
        try:
            yield name, load_image_file(paths[name], scene.camera), None
        except ValueError as exc:
            problem = str(exc).replace(f"{paths[name]}: ", "")
            yield name, None, bad_frame(name, problem.replace(", the camera", ", camera"))


def _video_frames(path: Path, scene, max_bad: int = 10):
    from ..io.video import VideoSource

    n = len(VideoSource(path, scene))  # raises InputError when it cannot be opened
    cap = cv2.VideoCapture(str(path))
    H, W = scene.camera.shape
    i = bad = 0
    try:
        while n <= 0 or i < n:
            name = f"{i:05d}"
            ok, bgr = cap.read()
            i += 1
            if not ok or bgr is None or bgr.ndim != 3:
                if n <= 0:
                    break
                bad += 1
                if bad > max_bad:
                    break
                yield name, None, bad_frame(f"{path.name}#{name}", "undecodable")
                continue
            bad = 0
            if bgr.shape[:2] != (H, W):
                size = f"frame is {bgr.shape[1]}x{bgr.shape[0]}, camera is {W}x{H}"
                yield name, None, bad_frame(f"{path.name}#{name}", size)
                continue
            yield name, np.ascontiguousarray(bgr[..., ::-1]), None
    finally:
        cap.release()
    return n


def segment_to_folder(source, out, *, scene=None, progress: bool = False, command: str | None = None):
    """Segment every frame of a dataset folder's ``images/`` or of a video into ``out``.

    Parameters
    ----------
    source : str or Path
        A dataset folder (``scene.yaml``, ``images/``) or a video file.
    out : str or Path
        The output folder (created).
    scene : Scene, optional
        Overrides the dataset's scene; required for a video.
    progress : bool
        Show a progress bar.
    command : str, optional
        Recorded in ``segment.meta.json``.

    Returns
    -------
    list of SegmentedFrame
        One per frame, in order.

    Raises
    ------
    InputError
        If the source cannot be read (no such folder or video, no scene, no images).
    """
    from tqdm import tqdm

    from ..io.video import is_video
    from ..model.scene import read_scene, write_scene

    source, out = Path(source), Path(out)
    video = is_video(source)
    if video:
        if scene is None:
            raise InputError(f"{source}: a video needs --scene FILE (the camera and the arm)")
        frames, total = _video_frames(source, scene), None
        segmenter = ArmSegmenter(scene)
    elif source.is_dir():
        scene = scene if scene is not None else read_scene(source / "scene.yaml")
        frames = _dataset_frames(source, scene)
        total = None
        entry = arm_entry(scene)

        def segmenter(image):
            return segment_image(image, scene, entry=entry)

    elif not source.exists():
        raise InputError(f"{source}: no such dataset folder or video file")
    else:
        raise InputError(f"{source}: neither a dataset folder nor a video file")
    (out / "masks").mkdir(parents=True, exist_ok=True)
    rows: list[SegmentedFrame] = []
    for name, image, error in tqdm(frames, total=total, desc="segment", unit="frame", disable=not progress):
        if error is not None:
            rows.append(SegmentedFrame(name, error, 0))
            continue
        res = segmenter(image)
        mask = res.mask
        cv2.imwrite(str(out / "masks" / f"{name}.png"), mask.astype(np.uint8) * 255)
        area = int(np.count_nonzero(mask))
        rows.append(SegmentedFrame(name, OK if area else NO_ARM, area))
    if not rows:
        raise InputError(f"{source}: no frames")
    prov = {"written_by": f"poseflex-classic {__version__}", "segment": str(source)}
    write_scene(out / "scene.yaml", scene, provenance=prov)
    if not video and (source / "poses.csv").is_file() and source.resolve() != out.resolve():
        shutil.copyfile(source / "poses.csv", out / "poses.csv")
    with open(out / "segment.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "status", "area_px"])
        for r in rows:
            w.writerow([r.frame, r.status, r.area_px])
    meta = {
        "tool": f"poseflex-classic {__version__}",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": command,
        "source": str(source),
        "frames": len(rows),
        "no_arm": sum(r.status == NO_ARM for r in rows),
        "bad_frames": sum(r.status.startswith("bad-frame") for r in rows),
    }
    (out / "segment.meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return rows
