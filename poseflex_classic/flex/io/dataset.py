"""Flexible-arm datasets and pose CSV files (SPEC section 5).

A dataset is a folder with ``scene.yaml``, ``camera.yaml``, ``masks/<frame>.png`` and/or
``images/<frame>.png`` and, where known, ``poses.csv``. Frames are the file stems, processed in
sorted order. Simulated datasets also hold ``depth/<frame>.png`` (16-bit, 0.01 mm units, 0 where
there is no arm) and, when corrupted, ``masks_clean/`` with the uncorrupted masks.

A frame that cannot be read becomes a :class:`~poseflex_classic.estimators.FlexFrame` with its
``error`` set, so it turns into a failed row, never a crash and never a missing row.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..base import FlexFrame, FlexResult, bad_frame
from ..model.arm import PCCPose
from ..model.scene import Scene, read_scene

__all__ = [
    "DEPTH_SCALE",
    "FlexDataset",
    "load_image_file",
    "load_mask",
    "read_pose_csv",
    "write_pose_csv",
]

DEPTH_SCALE = 100.0  # depth PNG units per mm
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def load_mask(path, camera=None) -> np.ndarray:
    """Read a binary robot mask (8-bit, 0 background, 255 robot) as a bool array.

    Raises
    ------
    ValueError
        If the file is unreadable, not 8-bit single channel, not binary, or of the wrong size.
    """
    path = Path(path)
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(f"{path}: cannot read image")
    if m.dtype != np.uint8:
        raise InputError(f"{path}: mask must be 8-bit, got {m.dtype}")
    if m.ndim == 3:
        if m.shape[2] == 1 or np.all(m == m[..., :1]):
            m = m[..., 0]
        else:
            raise InputError(f"{path}: mask must be single channel")
    if camera is not None and m.shape != camera.shape:
        raise InputError(
            f"{path}: mask is {m.shape[1]}x{m.shape[0]}, the camera is {camera.width}x{camera.height}"
        )
    values = np.unique(m)
    if not set(values.tolist()) <= {0, 255}:
        raise InputError(f"{path}: mask is not binary (values other than 0 and 255)")
    return m == 255


def load_image_file(path, camera=None) -> np.ndarray:
    """Read a colour image as RGB uint8, checking its size against the camera."""
    path = Path(path)
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise InputError(f"{path}: cannot read image")
    if camera is not None and im.shape[:2] != camera.shape:
        raise InputError(
            f"{path}: image is {im.shape[1]}x{im.shape[0]}, the camera is {camera.width}x{camera.height}"
        )
    return im[..., ::-1].copy()


def _fmt(x: float) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else repr(float(x))


def write_pose_csv(
    out,
    frames: Sequence[str],
    poses: Sequence[PCCPose | FlexResult | None],
    *,
    n_segments: int | None = None,
    estimate: bool | None = None,
) -> str:
    """Write a pose CSV, truth or estimate (SPEC section 5).

    Parameters
    ----------
    out : path, file object or None
        Where to write; None returns the text only.
    frames : sequence of str
    poses : sequence of PCCPose or FlexResult
        PCCPose rows make a truth file; FlexResult rows add ``<column>_std``, ``cost`` and
        ``status`` (failed rows keep their frame and status, with empty values).
    n_segments : int, optional
        Needed when no row has a pose.

    Returns
    -------
    text : str
    """
    if len(frames) != len(poses):
        raise ValueError(f"frames and poses differ in length ({len(frames)} vs {len(poses)})")
    if estimate is None:
        estimate = any(isinstance(p, FlexResult) for p in poses)
    if n_segments is None:
        for p in poses:
            pose = p.pose if isinstance(p, FlexResult) else p
            if pose is not None:
                n_segments = pose.n_segments
                break
    if n_segments is None:
        raise ValueError("n_segments is needed when no row has a pose")
    names = PCCPose.names(n_segments)
    header = ["frame", *names]
    if estimate:
        header += [f"{c}_std" for c in names] + ["cost", "status"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for name, p in zip(frames, poses, strict=True):
        res = p if isinstance(p, FlexResult) else FlexResult(p)
        usable = res.has_pose
        # SPEC: a row has values whenever the method has a pose (ok, uncertain, poor-fit,
        # predicted); a frame that fails keeps its row with empty values and its status
        q = res.pose.as_array() if usable else np.full(n_segments + 2, np.nan)
        row = [name, *(_fmt(v) for v in q)]
        if estimate:
            std = res.std if res.std is not None and usable else np.full(n_segments + 2, np.nan)
            row += [_fmt(v) for v in std] + [_fmt(res.cost), res.status]
        w.writerow(row)
    text = buf.getvalue()
    if out is not None:
        if hasattr(out, "write"):
            out.write(text)
        else:
            Path(out).write_text(text)
    return text


@dataclass(frozen=True, eq=False)
class PoseTable:
    """A pose CSV in arrays.

    Attributes
    ----------
    frames : list of str
    q : (N, n + 2) ndarray
        Poses (NaN rows where a frame failed).
    std : (N, n + 2) ndarray or None
    cost : (N,) ndarray or None
    status : list of str
    """

    frames: list
    q: np.ndarray
    std: np.ndarray | None
    cost: np.ndarray | None
    status: list

    @property
    def n_segments(self) -> int:
        return self.q.shape[1] - 2


def read_pose_csv(path) -> PoseTable:
    """Read a pose CSV (truth or estimate).

    Raises
    ------
    ValueError
        Naming the file and the problem (missing columns, a non-number, no rows).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read pose file ({exc.strerror or exc})") from exc
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise InputError(f"{path}: empty pose file")
    header = [h.strip() for h in rows[0]]
    if not header or header[0] != "frame":
        raise InputError(f"{path}: first column must be 'frame'")
    bends = [h for h in header if h.startswith("bend_") and not h.endswith("_std")]
    n = len(bends)
    names = PCCPose.names(n)
    missing = [c for c in names if c not in header]
    if n == 0 or missing:
        raise InputError(f"{path}: missing column(s) {', '.join(missing or ['bend_1'])}")
    col = {h: i for i, h in enumerate(header)}
    has_std = all(f"{c}_std" in col for c in names)

    def num(row, key, line):
        i = col[key]
        v = row[i].strip() if i < len(row) else ""
        if v == "":
            return np.nan
        try:
            return float(v)
        except ValueError:
            raise InputError(f"{path}: line {line}: '{key}' is not a number: {v!r}") from None

    frames, q, std, cost, status = [], [], [], [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        frames.append(row[0])
        q.append([num(row, c, line) for c in names])
        if has_std:
            std.append([num(row, f"{c}_std", line) for c in names])
        cost.append(num(row, "cost", line) if "cost" in col else np.nan)
        st = row[col["status"]].strip() if "status" in col and col["status"] < len(row) else ""
        if not st:
            st = "ok" if np.all(np.isfinite(q[-1])) else "missing"
        status.append(st)
    return PoseTable(
        frames,
        np.array(q, dtype=float).reshape(-1, n + 2),
        np.array(std, dtype=float).reshape(-1, n + 2) if has_std else None,
        np.array(cost, dtype=float) if "cost" in col else None,
        status,
    )


class FlexDataset:
    """A flexible-arm dataset folder (read side).

    Parameters
    ----------
    root : str or Path
        The folder holding ``scene.yaml``.

    Raises
    ------
    ValueError
        If the folder, its scene or its frames cannot be found.
    """

    def __init__(self, root) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"{self.root}: not a dataset folder")
        self.scene: Scene = read_scene(self.root / "scene.yaml")
        names = set()
        for sub in ("masks", "images"):
            d = self.root / sub
            if d.is_dir():
                names |= {p.stem for p in d.iterdir() if p.suffix.lower() in _IMAGE_EXT}
        if not names:
            raise InputError(f"{self.root}: no frames in masks/ or images/")
        self.frames: list[str] = sorted(names)

    def __len__(self) -> int:
        return len(self.frames)

    def _find(self, sub: str, name: str) -> Path | None:
        for ext in _IMAGE_EXT:
            p = self.root / sub / f"{name}{ext}"
            if p.exists():
                return p
        return None

    def frame(self, name: str, *, load_image: bool = True) -> FlexFrame:
        """Load one frame; a problem becomes the frame's ``error``, never an exception."""
        cam = self.scene.camera
        mask = image = None
        try:
            mp = self._find("masks", name)
            if mp is not None:
                mask = load_mask(mp, cam)
            ip = self._find("images", name)
            if ip is not None and (load_image or mask is None):
                image = load_image_file(ip, cam)
        except ValueError as exc:
            return FlexFrame(name, error=_short_reason(str(exc), self.root))
        if mask is None and image is None:
            return FlexFrame(name, error=bad_frame(name, "no mask or image file"))
        return FlexFrame(name, mask=mask, image=image)

    def __iter__(self) -> Iterator[FlexFrame]:
        for name in self.frames:
            yield self.frame(name)

    def iter_frames(self, *, load_image: bool = True) -> Iterator[FlexFrame]:
        for name in self.frames:
            yield self.frame(name, load_image=load_image)

    def truth(self) -> PoseTable | None:
        """Ground truth from ``poses.csv``, or None where it is absent."""
        p = self.root / "poses.csv"
        return read_pose_csv(p) if p.exists() else None

    def clean_mask(self, name: str) -> np.ndarray:
        """The uncorrupted mask (``masks_clean/``, or ``masks/`` when the data is clean)."""
        p = self._find("masks_clean", name) or self._find("masks", name)
        if p is None:
            raise InputError(f"{self.root}: no mask for frame {name}")
        return load_mask(p, self.scene.camera)



def _short_reason(message: str, root: Path | None = None) -> str:
    """``'bad-frame: masks/<frame>.png: <problem>'`` for a status column (paths made relative)."""
    if root is not None:
        message = message.replace(f"{root}/", "")
    return "bad-frame: " + message.replace(",", ";")[:160]
