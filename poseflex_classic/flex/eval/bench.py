"""The flexible-arm benchmark behind ``poseflex bench``.

Every registered flexible-arm estimator runs on the same simulated frames of the default scene:
the paper's groups G1, G2, G3 on clean data, then G3 under mask noise and occlusion, then a
30 fps sequence with lost (10 %), partly occluded (20 %) and blurred (10 %) frames. Temporal
methods (trackers, ``temporal = True``) run on the sequence only, per-frame methods everywhere.
The tables put the methods side by side with ms/frame (CPU time of this process, so other load
on a shared machine does not inflate it) and quote the paper's SKL means on its real data for
reference (not the same data: ours are exact synthetic renders). One-time set-up (building the
estimator: CasADi code generation and compiled kernels, tables) is reported on its own line,
with the first frame's extra time (numba's first calls), never as per-frame speed.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from ...estimators import available, make_flex
from ..model.scene import default_scene
from ..sim.sequence import simulate_sequence
from ..sim.simulate import simulate_frames
from .metrics import flex_errors_deg, format_side_by_side, summarize_flex
from .pipeline import frames_from_arrays

__all__ = ["CONDITIONS", "PAPER_SKL_MEAN_DEG", "flex_section", "parse_timing_args", "run_flex_bench"]


def parse_timing_args(parser, argv=None):
    """Parse a benchmark script's arguments, with ``--cv-threads``, and pin OpenCV's pool to it.

    With one thread (the default) CPU time (``time.process_time``) counts no idle spinning of
    OpenCV's worker pool.
    """
    import cv2

    parser.add_argument(
        "--cv-threads",
        type=int,
        default=1,
        help="OpenCV worker threads (default 1: CPU time then counts no idle spinning of its pool)",
    )
    args = parser.parse_args(argv)
    cv2.setNumThreads(args.cv_threads)
    return args


CONDITIONS = (
    ("G1", "G1", None),
    ("G2", "G2", None),
    ("G3", "G3", None),
    ("G3 + mask-noise", "G3", "mask-noise:0.5"),
    ("G3 + occlusion", "G3", "occlusion:0.5"),
    ("sequence", "sequence", None),
)

# The flexible-arm paper's SKL baseline on its real data (mean errors, degrees; Tables 1-3).
PAPER_SKL_MEAN_DEG = {
    "G1": {"delta": 41.86},
    "G2": {"delta": 48.67},
    "G3": {"alpha": 14.85, "beta": 19.59, "gamma": 29.11, "delta": 56.60},
}


def _timed_run(est, inputs, *, progress: bool, desc: str):
    """Results and the CPU seconds of each frame (a sequence method's frames are timed as they come)."""
    from tqdm import tqdm

    times, results = [], []
    t0 = time.process_time()
    for res in tqdm(
        est.estimate_sequence(inputs), total=len(inputs), desc=desc, unit="frame", disable=not progress, leave=False
    ):
        t1 = time.process_time()
        times.append(t1 - t0)
        results.append(res)
        t0 = t1
    return results, times


def machine_line() -> str:
    """Which machine and how many threads the timings are from."""
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    try:
        import cv2

        cv = cv2.getNumThreads()
    except ImportError:  # pragma: no cover - OpenCV is a dependency
        cv = "?"
    return (
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"OMP_NUM_THREADS={threads}, OpenCV threads {cv}; times are CPU time of this process"
    )


def run_flex_bench(
    *, n: int = 30, seed: int = 0, methods=None, conditions=CONDITIONS, progress: bool = False, setup=None, errors=None
):
    """Run methods on each condition; returns ``{condition: {method: (stats, ms_per_frame)}}``.

    ``setup``, a dict, receives per method the one-time set-up in CPU seconds: building the
    estimator plus its first frame's time beyond the median frame's (first calls compile).
    ``errors``, a dict, receives ``{condition: {"truth": (N, d), method: (N, d) errors in deg}}``
    (NaN for a frame without a pose), for plots.
    """
    scene = default_scene()
    methods = list(methods) if methods is not None else available("flex")
    estimators, first = {}, {}
    for m in methods:  # built once, reused on every condition
        t0 = time.process_time()
        estimators[m] = make_flex(m, scene)
        first[m] = time.process_time() - t0
    out = {}
    for k, (label, group, corrupt) in enumerate(conditions):
        if group == "sequence":
            frames = list(simulate_sequence(scene, T=3 * n, seed=seed + k))
        else:
            frames = list(simulate_frames(scene, group=group, n=n, seed=seed + k, corrupt=corrupt))
        truth = [f.pose.as_array() for f in frames]
        inputs = frames_from_arrays([f.name for f in frames], [f.mask for f in frames], [f.image for f in frames])
        out[label] = {}
        for m, est in estimators.items():
            if getattr(est, "temporal", False) and group != "sequence":
                continue
            results, times = _timed_run(est, inputs, progress=progress, desc=f"{label} {m}")
            if m in first:  # the method's first run: its first frame's extra time is set-up
                extra = max(times[0] - sorted(times)[len(times) // 2], 0.0)
                first[m] += extra
                times[0] -= extra
            pred = [r.pose.as_array() if r.has_pose else [float("nan")] * len(truth[0]) for r in results]
            out[label][m] = (summarize_flex(truth, pred), 1000.0 * sum(times) / max(len(times), 1))
            if errors is not None:
                errors.setdefault(label, {"truth": np.asarray(truth)})[m] = flex_errors_deg(truth, pred)
            if setup is not None and m in first:
                setup[m] = first.pop(m)
    return out


def flex_section(*, n=None, seed: int = 0, quick: bool = False, progress: bool = True) -> str:
    """Text of the flexible-arm benchmark tables."""
    n = n or (8 if quick else 30)
    methods = available("flex")
    lines = [
        f"== Flexible arm: {n} frames per condition ({3 * n} in the sequence), default endoscope scene, seed {seed} =="
    ]
    if not methods:
        return "\n".join([*lines, "no flexible-arm estimators are registered"])
    setup: dict = {}
    res = run_flex_bench(n=n, seed=seed, methods=methods, progress=progress, setup=setup)
    return "\n".join([*lines, format_flex_bench(res, setup)])


def format_flex_bench(res: dict, setup: dict) -> str:
    """The tables of :func:`run_flex_bench`'s results, with the machine and set-up lines."""
    lines = [machine_line()]
    lines.append(
        "one-time set-up (CPU s, estimator build + first calls): " + ", ".join(f"{m} {t:.1f}" for m, t in setup.items())
    )
    for label, per in res.items():
        stats = {m: s for m, (s, _) in per.items()}
        ms = {m: f"{t:.1f}" for m, (_, t) in per.items()}
        lines.append("")
        lines.append(format_side_by_side(stats, title=f"-- {label} --", extra={"ms/frame": ms}))
        paper = PAPER_SKL_MEAN_DEG.get(label)
        if paper:
            quoted = ", ".join(f"{k} {v:.2f}" for k, v in paper.items())
            lines.append(f"paper SKL on its real data (mean, deg): {quoted}")
    return "\n".join(lines)
