"""Fit the per-parameter factor on the Gauss-Newton one-sigma of the silhouette fit.

Runs the fit with ``sigma_scale=1`` on boundary-noise masks (``mask-noise:0.5``) from seeds
that the benchmark does not use, and prints, per parameter, the 68th percentile of
``|error| / sigma``: the factor that makes 68 % of these errors fall within one reported sigma.
Those factors are the default ``sigma_scale`` of :class:`SilhouetteFitEstimator`; check them on
the benchmark's own seeds with ``benchmarks/bench_fit.py``. Not run by the tests.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/calibrate_sigma.py --n 40
"""

from __future__ import annotations

import argparse

import numpy as np

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator, fit_result_arrays
from poseflex_classic.flex.model.arm import canonical_array, wrap_angle
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.simulate import simulate_frames

HELD_OUT_SEEDS = (900, 901, 902, 903)  # bench_fit.py uses 100-102 and 7


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="frames per seed")
    ap.add_argument("--corrupt", default="mask-noise:0.5")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(HELD_OUT_SEEDS))
    args = ap.parse_args()
    scene = default_scene()
    fit = SilhouetteFitEstimator(scene, sigma_scale=1.0)
    ratios = []
    for seed in args.seeds:
        frames = list(simulate_frames(scene, group="G3", n=args.n, seed=seed, corrupt=args.corrupt))
        res = [fit.estimate(FlexFrame(f.name, mask=f.mask)) for f in frames]
        q, s = fit_result_arrays(res, 4)
        t = canonical_array(np.array([f.pose.as_array() for f in frames]))
        e = q - t
        e[:, -1] = wrap_angle(e[:, -1])
        ratios.append(np.abs(e) / s)
    z = np.vstack(ratios)
    k = np.nanpercentile(z, 68, axis=0)
    print(f"{len(z)} frames, {args.corrupt}; 68th percentile of |error| / sigma per parameter:")
    print("sigma_scale = (" + ", ".join(f"{v:.2f}" for v in k) + ")")


if __name__ == "__main__":
    main()
