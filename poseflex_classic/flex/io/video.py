"""Frames of a video file (``cv2.VideoCapture``), segmented into masks, as estimator input.

``estimate flex VIDEO --scene scene.yaml`` reads a video frame by frame and segments each with
:func:`poseflex_classic.flex.segment.segment_arm`. Frames are named by their index (``00000``, ...).
A frame that cannot be decoded becomes a :class:`~poseflex_classic.estimators.FlexFrame` with its
``error`` set (so a failed or predicted row), and reading goes on with the next frame; reading
stops at the container's frame count, or after ``max_bad`` undecodable frames in a row.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..base import FlexFrame, bad_frame

__all__ = ["VIDEO_EXT", "VideoSource", "is_video"]

VIDEO_EXT = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm")


def is_video(path) -> bool:
    """True when ``path`` is a file with a video extension."""
    p = Path(path)
    return p.is_file() and p.suffix.lower() in VIDEO_EXT


class VideoSource:
    """Iterable of :class:`FlexFrame` from a video file, masks by the colour segmenter.

    Parameters
    ----------
    path : str or Path
    scene : Scene
        Frames must match its camera size (a mismatching frame becomes an error frame).
    max_bad : int
        Consecutive undecodable frames after which reading stops.
    segment_options : dict, optional
        Passed to :func:`~poseflex_classic.flex.segment.segment_arm`.

    Raises
    ------
    ValueError
        If the file cannot be opened as a video.
    """

    def __init__(self, path, scene, *, max_bad: int = 10, segment_options: dict | None = None) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such video file")
        cap = cv2.VideoCapture(str(self.path))
        ok = cap.isOpened()
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
        self.fps = float(cap.get(cv2.CAP_PROP_FPS)) if ok else 0.0
        cap.release()
        if not ok:
            raise InputError(f"{self.path}: cannot open as a video")
        self.scene = scene
        self.n_frames = max(n, 0)
        self.max_bad = int(max_bad)
        self.segment_options = dict(segment_options or {})
        self.names: list[str] = []

    def __len__(self) -> int:
        return self.n_frames

    def _frame(self, name: str, bgr) -> FlexFrame:
        from ..segment import segment_arm

        if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
            return FlexFrame(name, error=bad_frame(f"{self.path.name}#{name}", "undecodable"))
        if bgr.shape[:2] != self.scene.camera.shape:
            H, W = self.scene.camera.shape
            size = f"frame is {bgr.shape[1]}x{bgr.shape[0]}, camera is {W}x{H}"
            return FlexFrame(name, error=bad_frame(f"{self.path.name}#{name}", size))
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        try:
            # each frame on its own (no colour model carried over), so a range of frames is
            # segmented exactly as a read from the start would (batches split videos by range)
            mask = segment_arm(rgb, self.scene, **self.segment_options)
        except ValueError as exc:
            return FlexFrame(name, image=rgb, error=bad_frame(f"{self.path.name}#{name}", f"segmentation: {str(exc)[:60]}"))
        return FlexFrame(name, mask=np.asarray(mask, dtype=bool), image=rgb)

    def __iter__(self) -> Iterator[FlexFrame]:
        return self.frames()

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[FlexFrame]:
        """Frames ``start`` to ``stop`` (end exclusive; None: to the end), read in order.

        The frames before ``start`` are grabbed, not decoded into images, so a range yields
        exactly the frames (names, errors, masks) that a read from the start would.
        """
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        self.names = []
        i = bad = 0
        try:
            while (self.n_frames <= 0 or i < self.n_frames) and (stop is None or i < stop):
                name = f"{i:05d}"
                skip = i < start
                if skip:
                    ok, bgr = cap.grab(), None
                else:
                    ok, bgr = cap.read()
                if not ok:
                    if self.n_frames <= 0:  # unknown length: the end of the stream
                        break
                    bad += 1
                    if bad > self.max_bad:
                        break
                    if not skip:
                        self.names.append(name)
                        yield FlexFrame(name, error=bad_frame(f"{self.path.name}#{name}", "undecodable"))
                    i += 1
                    continue
                bad = 0
                if not skip:
                    self.names.append(name)
                    yield self._frame(name, bgr)
                i += 1
        finally:
            cap.release()
