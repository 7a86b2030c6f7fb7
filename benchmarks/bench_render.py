"""Renderer speed: CPU ms per 640x480 mask and per full frame (mask, image, depth), one core.

    OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--n 50]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_frame, render_mask
from poseflex_classic.flex.sim.simulate import sample_poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=50)
    args = ap.parse_args()
    scene = default_scene()
    poses = sample_poses("G3", args.n, rng=0)
    render_mask(scene, poses[0])  # warm up
    t = []
    for q in poses:
        t0 = time.process_time()
        render_mask(scene, q)
        t.append(time.process_time() - t0)
    t = np.array(t) * 1000
    print(f"mask  640x480: median {np.median(t):.1f} ms, mean {t.mean():.1f} ms, p90 {np.percentile(t, 90):.1f} ms (CPU, n={args.n})")
    t = []
    for i, q in enumerate(poses[: max(5, args.n // 5)]):
        t0 = time.process_time()
        render_frame(scene, q, rng=i)
        t.append(time.process_time() - t0)
    t = np.array(t) * 1000
    print(f"frame 640x480 (mask + image + depth): median {np.median(t):.0f} ms (CPU, n={len(t)})")


if __name__ == "__main__":
    main()
