"""Benchmark of the skeleton estimator and the colour segmenter (issue 3's targets).

Run from the repository root (one core, so ms/frame is comparable):

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_skeleton.py --n 30

Pose accuracy on the conditions of ``poseflex bench`` (same seeds), on the given masks; then
the same G3 frames estimated from colour images through the segmenter; then the segmenter's
IoU against the renderer's ground-truth masks, clean and corrupted. Not run by the tests.

Speed is CPU time per frame (``time.process_time``), after one warm-up frame that loads the
compiled residuals; the machine is shared, so wall-clock time is not used. Every row with a pose
is scored (``ok``, ``uncertain`` and ``poor-fit`` alike, SPEC section 5); rows without one
(failures) count as failures; ``--ok-only`` scores ``ok`` rows only (the tables before issue 17).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.eval.bench import CONDITIONS, PAPER_SKL_MEAN_DEG
from poseflex_classic.flex.eval.metrics import format_flex_table, summarize_flex
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.segment import iou, segment_arm
from poseflex_classic.flex.sim.sequence import simulate_sequence
from poseflex_classic.flex.sim.simulate import simulate_frames
from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator

SEG_CONDITIONS = ("clean", "occlusion:0.5", "blur:0.5", "dark:0.5", "bright:0.5")


def run(estimator, frames, use_image=False, ok_only=False):
    truth, pred, statuses, cpu = [], [], {}, []
    for f in frames:
        ff = FlexFrame(f.name, image=f.image) if use_image else FlexFrame(f.name, mask=f.mask)
        t0 = time.process_time()
        r = estimator.safe_estimate(ff)
        cpu.append(time.process_time() - t0)
        statuses[r.status] = statuses.get(r.status, 0) + 1
        scored = r.ok if ok_only else r.has_pose
        pred.append(r.pose.as_array() if scored else [np.nan] * len(f.pose.as_array()))
        truth.append(f.pose.as_array())
    ms = 1000.0 * float(np.mean(cpu)) if cpu else float("nan")
    return summarize_flex(truth, pred), ms, statuses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ok-only", action="store_true", help="score only rows whose status is ok")
    ap.add_argument(
        "--no-segmenter", action="store_true", help="skip the colour-image rows and the segmenter's IoU"
    )
    args = ap.parse_args()
    cv2.setNumThreads(1)
    scene = default_scene()
    est = SkeletonEstimator(scene)
    warm = next(iter(simulate_frames(scene, group="G3", n=1, seed=12345)))
    est.safe_estimate(FlexFrame("warm-up", mask=warm.mask))
    g3 = None
    for k, (label, group, corrupt) in enumerate(CONDITIONS):
        if group == "sequence":  # as poseflex bench: a simulated sequence of 3 n frames
            frames = list(simulate_sequence(scene, T=3 * args.n, seed=args.seed + k))
        else:
            frames = list(
                simulate_frames(scene, group=group, n=args.n, seed=args.seed + k, corrupt=corrupt)
            )
        if label == "G3":
            g3 = frames
        stats, ms, st = run(est, frames, ok_only=args.ok_only)
        print(
            format_flex_table(
                stats, title=f"-- skeleton, {label}: {ms:.1f} CPU ms/frame, status {st} --"
            )
        )
        if label in PAPER_SKL_MEAN_DEG:
            quoted = ", ".join(f"{a} {v:.2f}" for a, v in PAPER_SKL_MEAN_DEG[label].items())
            print(f"paper SKL on its real data (mean, deg): {quoted}")
        print()
    if args.no_segmenter:
        return
    stats, ms, st = run(est, g3, use_image=True, ok_only=args.ok_only)
    print(
        format_flex_table(
            stats, title=f"-- skeleton, G3 from colour (segmenter): {ms:.1f} CPU ms/frame, {st} --"
        )
    )
    print()
    print("segmenter IoU vs the renderer's mask (G3 poses):")
    print(f"{'condition':>16} {'mean':>7} {'median':>7} {'min':>7} {'ms':>6}")
    for j, cond in enumerate(SEG_CONDITIONS):
        corrupt = None if cond == "clean" else cond
        frames = list(simulate_frames(scene, group="G3", n=args.n, seed=100 + j, corrupt=corrupt))
        t0 = time.process_time()
        masks = [segment_arm(f.image) for f in frames]
        ms = 1000.0 * (time.process_time() - t0) / len(frames)
        v = np.array([iou(m, f.clean_mask) for m, f in zip(masks, frames, strict=True)])
        print(f"{cond:>16} {v.mean():7.3f} {np.median(v):7.3f} {v.min():7.3f} {ms:6.1f}")


if __name__ == "__main__":
    main()
