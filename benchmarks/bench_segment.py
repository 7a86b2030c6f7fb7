"""Benchmark of the endoscope segmenter (issue 18's targets): IoU per condition and ms per frame.

Run from the repository root (one core, so ms/frame is comparable):

    OMP_NUM_THREADS=1 python benchmarks/bench_segment.py --n 10 --scenes 6 --scene-seed 2000

G3 frames of the default scene and of ``--scenes`` random scenes (seeds ``--scene-seed`` + 0,
1, ...), each under clean, bright, dark, occlusion (water and bubbles) and rotational blur at
strength 0.5, with the renderer's varied looks. The IoU is against the exact mask (under blur
the blurred mask; under water and bubbles the whole arm, which shows through them); "with the
scene" is :func:`segment_image` given the scene, "image only" is ``segment_arm(image)``, what an
estimator's one input check calls today. Settings were chosen on the default scene's poses with
seeds 0-60 and random scenes 0-9, later (the local half-contrast boundary, the cut of pieces
hanging off the arm) on random scenes 1000-1019; report on other seeds (scene seeds from 2000,
frame seeds from 500; the issue-18 figures: ``--n 6 --scenes 5 --scene-seed 3000``, ``--scenes 8
--scene-seed 4000`` and ``--n 12 --scenes 12 --scene-seed 9200``; scenes 9100-9111 and 9300 on
are kept for others). Since b1b2704 the water and blur conditions have wider looks (murky water,
dark bubble rims, glints; an off-centre, uneven rotation): figures before and after differ. Speed is CPU time (``time.process_time``) per 640x480 frame of the default scene with
OpenCV on one thread. Not run by the tests.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from poseflex_classic.flex.eval.bench import machine_line, parse_timing_args
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.segment import arm_entry, iou, segment_arm, segment_image
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.simulate import simulate_frames

CONDITIONS = (
    ("clean", None),
    ("bright", "bright:0.5"),
    ("dark", "dark:0.5"),
    ("occlusion", "occlusion:0.5"),
    ("blur", "blur:0.5"),
)


def scene_ious(scene, n: int, seed: int):
    """``{condition: (with-scene IoUs, image-only IoUs)}`` and the with-scene CPU ms per frame."""
    entry = arm_entry(scene)
    out, ms = {}, []
    for k, (label, corrupt) in enumerate(CONDITIONS):
        a, b = [], []
        for f in simulate_frames(scene, group="G3", n=n, seed=seed + k, corrupt=corrupt):
            exact = f.mask if label == "blur" else f.clean_mask
            t0 = time.process_time()
            seg = segment_image(f.image, scene, entry=entry).mask
            ms.append(1000.0 * (time.process_time() - t0))
            a.append(iou(seg, exact))
            b.append(iou(segment_arm(f.image), exact))
        out[label] = (np.array(a), np.array(b))
    return out, ms


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10, help="frames per condition and scene")
    p.add_argument("--seed", type=int, default=500, help="first frame seed")
    p.add_argument("--scenes", type=int, default=6, help="random scenes")
    p.add_argument("--scene-seed", type=int, default=2000, help="first random scene's seed")
    p.add_argument("--timing-frames", type=int, default=40, help="frames timed on the default scene")
    args = parse_timing_args(p, argv)
    print(machine_line())
    scenes = [("default", default_scene())] + [
        (f"random {args.scene_seed + i}", random_scene(args.scene_seed + i)) for i in range(args.scenes)
    ]
    pooled = {label: ([], []) for label, _ in CONDITIONS}
    for si, (name, scene) in enumerate(scenes):
        res, _ = scene_ious(scene, args.n, args.seed + 10 * si)
        W, H = scene.camera.size
        cells = "  ".join(f"{lb} {np.median(a):.3f}/{np.median(b):.3f}" for lb, (a, b) in res.items())
        print(f"{name:12s} {W}x{H} r={scene.arm.radius:.2f} mm  median IoU scene/image-only: {cells}")
        for lb, (a, b) in res.items():
            if name != "default":
                pooled[lb][0].extend(a)
                pooled[lb][1].extend(b)
            else:
                default = res
    print()
    print(
        "condition    default scene: median (min), scene | image only      random scenes pooled: median (min), scene | image only"
    )
    for lb, _ in CONDITIONS:
        a, b = default[lb]
        ra, rb = np.array(pooled[lb][0] or [np.nan]), np.array(pooled[lb][1] or [np.nan])
        print(
            f"{lb:12s} {np.median(a):.3f} ({a.min():.3f}) | {np.median(b):.3f} ({b.min():.3f})"
            f"            {np.median(ra):.3f} ({np.nanmin(ra):.3f}) | {np.median(rb):.3f} ({np.nanmin(rb):.3f})"
        )
    # speed: 640x480 frames of the default scene, each condition
    scene = default_scene()
    entry = arm_entry(scene)
    frames = []
    for k, (_, corrupt) in enumerate(CONDITIONS):
        frames += [
            f.image
            for f in simulate_frames(
                scene, group="G3", n=max(args.timing_frames // len(CONDITIONS), 1), seed=900 + k, corrupt=corrupt
            )
        ]
    segment_image(frames[0], scene, entry=entry)  # warm-up
    ms = []
    for img in frames:
        t0 = time.process_time()
        segment_image(img, scene, entry=entry)
        ms.append(1000.0 * (time.process_time() - t0))
    ms0 = []
    for img in frames:
        t0 = time.process_time()
        segment_arm(img)
        ms0.append(1000.0 * (time.process_time() - t0))
    print(
        f"\nspeed, 640x480, {len(frames)} frames: with the scene median {np.median(ms):.1f} ms (p90 {np.percentile(ms, 90):.1f}); "
        f"image only (two passes) median {np.median(ms0):.1f} ms (p90 {np.percentile(ms0, 90):.1f}) [CPU time]"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
