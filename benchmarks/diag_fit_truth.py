"""Diagnostic of the silhouette fit: its cost terms at the true pose and at the pose it picks.

For each simulated frame: the errors (deg), the cost at the truth and at the estimate, and the
RMS of each residual group (centres, left and right edge points, tip cap; active points only).
A frame whose truth costs *more* than the estimate shows a model/renderer mismatch (the cost's
minimum is not at the truth); one whose truth costs less shows a search failure (a start or
basin was missed). Not run by the tests.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/diag_fit_truth.py --n 30 [--corrupt KIND]
"""

from __future__ import annotations

import argparse

import numpy as np

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator
from poseflex_classic.flex.mask import clean_mask, mask_signed_distance
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.simulate import simulate_frames


def group_rms(solver, res, act):
    """RMS (px) of the centre, left, right and cap residuals over the active points."""
    M = solver.model.n_samples
    a = act.astype(bool)
    out = []
    for sl in (slice(0, M), slice(M, 2 * M), slice(2 * M, 3 * M), slice(3 * M, None)):
        out.append(float(np.sqrt(np.mean(res[sl][a[sl]] ** 2))) if a[sl].any() else np.nan)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--corrupt", default=None)
    args = ap.parse_args()
    scene = default_scene()
    est = SilhouetteFitEstimator(scene)
    frames = simulate_frames(scene, group="G3", n=args.n, seed=args.seed, corrupt=args.corrupt)
    counts = {"ok": 0, "mismatch": 0, "search": 0}
    for i, f in enumerate(frames):
        r = est.estimate(FlexFrame(f.name, mask=f.mask))
        qt = f.pose.as_array()
        err = flex_errors_deg(qt[None], r.pose.as_array()[None])[0]
        sdf = mask_signed_distance(clean_mask(f.mask))
        solver = est.solver
        rt, re = solver.residuals(qt, sdf), solver.residuals(r.pose.as_array(), sdf)
        res_t, act_t, res_e, act_e = rt.values, rt.active, re.values, re.active
        c_t, c_e = solver.cost(res_t, act_t), solver.cost(res_e, act_e)
        kind = "ok" if np.nanmax(err) <= 5 else ("mismatch" if c_t >= c_e else "search")
        counts[kind] += 1
        print(
            f"{i:3d} q={np.round(qt, 2)} err_deg={np.round(err, 1)} cost truth {c_t:6.1f} "
            f"est {c_e:6.1f} | rms c/l/r/cap truth {np.round(group_rms(solver, res_t, act_t), 2)} "
            f"est {np.round(group_rms(solver, res_e, act_e), 2)} {kind if kind != 'ok' else ''}"
        )
    print("frames:", counts)


if __name__ == "__main__":
    main()
