"""Serial-arm datasets (SPEC section 5): folders, trajectories, ``joints.csv`` and the estimate CSV.

A dataset is a folder with ``robot.yaml``, ``camera.yaml``, ``images/<frame>.png`` and, where known,
``joints.csv`` (``frame,q_1,...,q_n``, radians). The estimate CSV is
``frame,q_1,...,q_n,ee_x,ee_y,ee_z,markers,status``; a failed frame keeps its row with empty values.

Trajectories follow the serial-arm paper's three experiments, each sweeping one joint with the
others held (``j1``, ``j2``, ``j3``), plus uniformly random poses (``random``).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .estimator import MarkerFrame, MarkerResult
from .robot import Robot, default_robot, write_robot

__all__ = [
    "EXPERIMENTS",
    "iter_frames",
    "read_estimate_csv",
    "read_joints_csv",
    "simulate_dataset",
    "trajectory",
    "write_estimate_csv",
    "write_joints_csv",
]

EXPERIMENTS = ("j1", "j2", "j3", "random")
#: The held pose of the sweeps and the ranges swept (degrees) for the default arm.
HOME_DEG = (0.0, 45.0, -60.0)
RANGES_DEG = ((-45.0, 45.0), (10.0, 90.0), (-120.0, -20.0))


def trajectory(experiment: str, n: int, *, rng=None, home_deg=HOME_DEG, ranges_deg=RANGES_DEG):
    """Joint angles ``(n, 3)`` radians for one experiment.

    ``j1``/``j2``/``j3`` sweep that joint across its range (a smooth back-and-forth, with a little
    random jitter from ``rng`` on the held joints); ``random`` draws every joint uniformly.

    Examples
    --------
    >>> np.rad2deg(trajectory("j2", 3, rng=0)[:, 1]).round(1).tolist()
    [10.0, 90.0, 10.0]
    """
    if experiment not in EXPERIMENTS:
        raise InputError(f"experiment must be one of {', '.join(EXPERIMENTS)}, got {experiment!r}")
    if n < 1:
        raise InputError(f"n must be >= 1, got {n}")
    rng = np.random.default_rng(rng)
    lo, hi = np.deg2rad(np.array(ranges_deg)).T
    if experiment == "random":
        return rng.uniform(lo, hi, (n, lo.size))
    j = int(experiment[1]) - 1
    q = np.tile(np.deg2rad(home_deg), (n, 1)) + rng.normal(0.0, np.deg2rad(1.0), (n, lo.size))
    s = 0.5 - 0.5 * np.cos(np.linspace(0.0, 2 * np.pi, n)) if n > 1 else np.zeros(1)
    q[:, j] = lo[j] + (hi[j] - lo[j]) * s
    return q


def _fmt(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.10g}"


def write_joints_csv(path, frames, q) -> Path:
    """``frame,q_1,...,q_n`` (radians)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", *[f"q_{j + 1}" for j in range(q.shape[1])]])
        for name, row in zip(frames, q, strict=True):
            w.writerow([name, *[_fmt(v) for v in row]])
    return path


def _read_csv(path) -> tuple[list[str], list[dict]]:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or reader.fieldnames[0] != "frame":
        raise InputError(f"{path}: expected a CSV whose first column is 'frame'")
    return list(reader.fieldnames), list(reader)


def _joint_columns(path, header) -> list[str]:
    cols = [c for c in header if c.startswith("q_") and c[2:].isdigit()]
    if not cols or cols != [f"q_{j + 1}" for j in range(len(cols))]:
        raise InputError(f"{path}: expected columns q_1..q_n")
    return cols


def read_joints_csv(path) -> tuple[list[str], np.ndarray]:
    """Frames and joint angles ``(T, n)`` from ``joints.csv``."""
    header, rows = _read_csv(path)
    cols = _joint_columns(path, header)
    try:
        q = np.array([[float(r[c]) for c in cols] for r in rows]).reshape(len(rows), len(cols))
    except ValueError as exc:
        raise InputError(f"{path}: a joint value is not a number ({exc})") from exc
    return [r["frame"] for r in rows], q


def write_estimate_csv(fh, names, results: list[MarkerResult], n: int) -> None:
    """Write the SPEC estimate CSV to an open text file."""
    w = csv.writer(fh, lineterminator="\n")
    w.writerow(
        ["frame", *[f"q_{j + 1}" for j in range(n)], "ee_x", "ee_y", "ee_z", "markers", "status"]
    )
    for name, res in zip(names, results, strict=True):
        if res.ok:
            vals = [_fmt(v) for v in res.q] + [_fmt(v) for v in res.ee]
        else:
            vals = [""] * (n + 3)
        w.writerow([name, *vals, res.markers, res.status])


def read_estimate_csv(path) -> dict:
    """``{'frame': [...], 'q': (T, n), 'ee': (T, 3), 'markers': (T,), 'status': [...]}``;
    failed rows hold NaN."""
    header, rows = _read_csv(path)
    cols = _joint_columns(path, header)
    for c in ("ee_x", "ee_y", "ee_z", "markers", "status"):
        if c not in header:
            raise InputError(f"{path}: missing column '{c}'")

    def num(s):
        return float(s) if s not in ("", None) else np.nan

    try:
        q = np.array([[num(r[c]) for c in cols] for r in rows]).reshape(len(rows), len(cols))
        ee = np.array([[num(r[c]) for c in ("ee_x", "ee_y", "ee_z")] for r in rows]).reshape(-1, 3)
        markers = np.array([int(r["markers"] or 0) for r in rows])
    except ValueError as exc:
        raise InputError(f"{path}: a value is not a number ({exc})") from exc
    return {
        "frame": [r["frame"] for r in rows],
        "q": q,
        "ee": ee,
        "markers": markers,
        "status": [r["status"] for r in rows],
    }


def iter_frames(dataset) -> tuple[list[str], Iterator[MarkerFrame]]:
    """Frame names (sorted stems of ``images/*.png``) and a lazy iterator of frames."""
    root = Path(dataset)
    images = root / "images"
    if not images.is_dir():
        raise InputError(f"{root}: no images/ folder")
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    names = [p.stem for p in paths]

    def gen():
        for p in paths:
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                yield MarkerFrame(p.stem, error="unreadable-image")
            else:
                yield MarkerFrame(p.stem, img)

    return names, gen()


def simulate_dataset(
    out,
    *,
    experiment: str = "random",
    n: int = 30,
    robot: Robot | None = None,
    T_cam_base=None,
    marker_size: float = 10.0,
    distance: float = 700.0,
    known_base: bool = False,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.6,
    supersample: int = 3,
    markers_fraction: float = 1.0,
    rng=None,
    provenance: dict | None = None,
    progress: bool = False,
) -> Path:
    """Render a serial-arm dataset with ground truth.

    Parameters
    ----------
    out : path
        The dataset folder (created).
    experiment : {'j1', 'j2', 'j3', 'random'}
    n : int
        Frames.
    robot : Robot, optional
        Default: :func:`default_robot` with ``marker_size`` and ``distance``; its ``T_cam_base`` (or
        ``T_cam_base``) places the camera. ``robot.yaml`` carries it only when ``known_base``.
    markers_fraction : float
        The share of frames rendered with the markers visible (the rest show the bare arm, as
        training images for the learned baseline); 1 by default, and then no extra random draw.
    rng : None, int or Generator
        Everything random (trajectory jitter, background, noise); same seed, same bytes.
    """
    from .render import MarkerRenderer

    rng = np.random.default_rng(rng)
    if robot is None:
        robot = default_robot(marker_size, distance, known_base=True)
    T = robot.T_cam_base if T_cam_base is None else T_cam_base
    renderer = MarkerRenderer(robot, T_cam_base=T, supersample=supersample)
    q = trajectory(experiment, n, rng=rng)
    q = np.clip(q, robot.q_min, robot.q_max)
    if not 0.0 <= markers_fraction <= 1.0:
        raise InputError(f"markers_fraction must be in [0, 1], got {markers_fraction}")
    show = np.ones(n, bool) if markers_fraction >= 1.0 else rng.random(n) < markers_fraction
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    info = dict(provenance or {})
    info.update(
        {
            "experiment": experiment,
            "frames": n,
            "noise_sigma": noise_sigma,
            "blur_sigma": blur_sigma,
            "markers_fraction": markers_fraction,
        }
    )
    info["true_T_cam_base"] = np.asarray(T).round(9).tolist()
    write_robot(
        out / "robot.yaml", robot.replace(T_cam_base=T if known_base else None), provenance=info
    )
    names = [f"{k:05d}" for k in range(n)]
    it = zip(names, q, strict=True)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=n, desc=f"simulate {experiment}", unit="frame")
    for k, (name, qk) in enumerate(it):
        img = renderer.render(
            qk, rng=rng, noise_sigma=noise_sigma, blur_sigma=blur_sigma, markers=bool(show[k])
        )
        cv2.imwrite(str(out / "images" / f"{name}.png"), img)
    write_joints_csv(out / "joints.csv", names, q)
    return out
