"""Fit the per-parameter factor on the Gauss-Newton one-sigma of the silhouette fit.

Runs the fit with ``sigma_scale=1`` on boundary-noise masks (``mask-noise:0.5``) from seeds
that the benchmark does not use, and prints, per parameter, the 68th percentile of
``|error| / sigma``: the factor that makes 68 % of these errors fall within one reported sigma.
Those factors are the default ``sigma_scale`` of :class:`SilhouetteFitEstimator`; check them on
the benchmark's own seeds with ``benchmarks/bench_fit.py``. Not run by the tests.

With ``--scene-seeds`` the frames come from random scenes
(:func:`~poseflex_classic.flex.sim.random_scene.random_scene`, two-segment ones only unless
``--segments`` says otherwise; tune on 1000-1011, report on others) instead of the default scene.
Only rows whose status is ``ok`` count (an ``uncertain`` row's sigma is a range, not a noise).

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/calibrate_sigma.py --n 40
    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/calibrate_sigma.py --scene-seeds 1002 1003 1006 1008 --n 20
"""

from __future__ import annotations

import argparse

import numpy as np

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator, fit_result_arrays
from poseflex_classic.flex.model.arm import canonical_array, wrap_angle
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.simulate import simulate_frames

HELD_OUT_SEEDS = (900, 901, 902, 903)  # bench_fit.py uses 100-102 and 7


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="frames per seed")
    ap.add_argument("--corrupt", default="mask-noise:0.5")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(HELD_OUT_SEEDS))
    ap.add_argument("--scene-seeds", type=int, nargs="+", default=None, help="random scenes instead of the default")
    ap.add_argument("--segments", type=int, default=2, help="with --scene-seeds: keep scenes with this many")
    args = ap.parse_args()
    if args.scene_seeds:
        scenes = [(s, random_scene(s)) for s in args.scene_seeds]
        scenes = [(s, sc) for s, sc in scenes if sc.arm.n_segments == args.segments]
        jobs = [(sc, s + 7) for s, sc in scenes]
    else:
        jobs = [(default_scene(), seed) for seed in args.seeds]
    ratios = []
    for scene, seed in jobs:
        fit = SilhouetteFitEstimator(scene, sigma_scale=1.0)
        d = scene.arm.n_segments + 2
        frames = list(simulate_frames(scene, group="G3", n=args.n, seed=seed, corrupt=args.corrupt))
        res = [fit.estimate(FlexFrame(f.name, mask=f.mask)) for f in frames]
        keep = np.array([r.status == "ok" for r in res])
        q, s = fit_result_arrays(res, d)
        t = canonical_array(np.array([f.pose.as_array() for f in frames]))
        e = q - t
        e[:, -1] = wrap_angle(e[:, -1])
        ratios.append((np.abs(e) / s)[keep])
    z = np.vstack(ratios)
    k = np.nanpercentile(z, 68, axis=0)
    print(f"{len(z)} frames, {args.corrupt}; 68th percentile of |error| / sigma per parameter:")
    print("sigma_scale = (" + ", ".join(f"{v:.2f}" for v in k) + ")")


if __name__ == "__main__":
    main()
