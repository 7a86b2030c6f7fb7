"""Library calls behind the flexible-arm commands: run an estimator over a dataset, score it.

Each CLI subcommand maps to one function here, so notebooks and scripts get exactly what the
command line does.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path

import numpy as np

from ..._threads import one_thread
from ..._version import __version__
from ...errors import InputError
from ...estimators import get_flex, make_flex
from ..base import FlexFrame, FlexResult
from ..io.dataset import FlexDataset, read_pose_csv, write_pose_csv
from .metrics import format_flex_table, stats_to_json, summarize_flex

__all__ = ["align_tables", "estimate_dataset", "evaluate_files", "run_estimator", "write_meta"]


def run_estimator(estimator, frames, *, progress: bool = False, total: int | None = None, desc: str = "estimate"):
    """Run an estimator over frames; returns ``(results, seconds_per_frame)``.

    One result per frame, in order: a frame that fails (or raises) becomes a failed result.
    """
    from tqdm import tqdm

    frames = list(frames) if total is None and not hasattr(frames, "__len__") else frames
    n = total if total is not None else len(frames)
    results: list[FlexResult] = []
    t0 = time.perf_counter()
    bar = tqdm(total=n, desc=desc, unit="frame", disable=not progress, leave=False)
    with one_thread():  # the same arithmetic as on a Dask worker (poseflex_classic._threads)
        for res in estimator.estimate_sequence(frames):
            results.append(res)
            bar.update(1)
    bar.close()
    dt = (time.perf_counter() - t0) / max(len(results), 1)
    return results, dt


def estimate_dataset(dataset, method: str, *, out=None, progress: bool = False, scene=None, **options) -> str:
    """Estimate every frame of a dataset folder or a video with a registered method; returns the CSV.

    Parameters
    ----------
    dataset : str, Path or FlexDataset
        A dataset folder (SPEC section 5), or a video file (frames segmented by colour).
    method : str
    scene : str, Path or Scene, optional
        The scene; required for a video, overrides the folder's ``scene.yaml`` otherwise.
    **options
        Passed to the estimator's constructor (e.g. ``smooth=True`` for ``track``).

    Raises
    ------
    ValueError
        For an unreadable dataset or video, an unknown method or an option it does not take
        (single frames never raise).
    """
    from ..io.video import VideoSource, is_video
    from ..model.scene import Scene, read_scene

    get_flex(method)  # an unknown method fails before any file is read
    if scene is not None and not isinstance(scene, Scene):
        scene = read_scene(scene)
    if not isinstance(dataset, FlexDataset) and is_video(dataset):
        if scene is None:
            raise InputError(f"{dataset}: a video needs --scene (the camera and arm)")
        source = VideoSource(dataset, scene)
    else:
        source = dataset if isinstance(dataset, FlexDataset) else FlexDataset(dataset)
        scene = scene or source.scene
    est = make_flex(method, scene, **options)
    frames = source.iter_frames() if isinstance(source, FlexDataset) else source
    results, _ = run_estimator(est, frames, progress=progress, total=len(source) or None, desc=method)
    names = source.frames if isinstance(source, FlexDataset) else source.names
    if len(results) != len(names):  # an estimator must never drop a frame
        raise RuntimeError(f"{method} returned {len(results)} results for {len(names)} frames")
    return write_pose_csv(out, names, results, n_segments=scene.arm.n_segments, estimate=True)


def write_meta(csv_path, info: dict) -> Path:
    """Record what produced an output: ``<file>.meta.json`` beside it."""
    p = Path(str(csv_path) + ".meta.json")
    meta = {
        "tool": f"poseflex-classic {__version__}",
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **info,
    }
    p.write_text(json.dumps(meta, indent=2) + "\n")
    return p


def align_tables(truth, pred):
    """Rows of ``pred`` in the order of ``truth``'s frames; a frame missing from pred is a failure.

    Every row with values is scored, whatever its status (``uncertain`` and ``poor-fit`` rows
    carry a pose, SPEC section 5); rows without values (failures) count as failed frames.
    """
    index = {f: i for i, f in enumerate(pred.frames)}
    if truth.n_segments != pred.n_segments:
        raise ValueError(f"truth has {truth.n_segments} bends, the estimate {pred.n_segments}")
    q = np.full_like(truth.q, np.nan)
    missing = 0
    for i, f in enumerate(truth.frames):
        j = index.get(f)
        if j is None:
            missing += 1
        else:
            q[i] = pred.q[j]  # NaN where the row has no values
    return q, missing


def evaluate_files(truth_path, pred_path) -> tuple[str, str]:
    """Paper-style table and JSON for a pose CSV against its truth."""
    truth = read_pose_csv(truth_path)
    pred = read_pose_csv(pred_path)
    q, missing = align_tables(truth, pred)
    stats = summarize_flex(truth.q, q)
    table = format_flex_table(stats, title=f"{Path(pred_path).name} vs {Path(truth_path).name}")
    if missing:
        table += f"\n{missing} frame(s) of the truth have no row in the estimate (counted as failed)"
    js = stats_to_json(stats, truth=str(truth_path), pred=str(pred_path), missing_rows=missing)
    return table, js


def frames_from_arrays(names, masks, images=None) -> list[FlexFrame]:
    """FlexFrames from in-memory masks (and images)."""
    images = images if images is not None else [None] * len(masks)
    return [FlexFrame(n, mask=m, image=im) for n, m, im in zip(names, masks, images, strict=True)]
