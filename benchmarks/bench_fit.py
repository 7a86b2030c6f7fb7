"""Benchmark of the silhouette fit (method ``fit``) on simulated default-scene data.

Prints, per condition (G3 clean, G3 + mask-noise, G3 + occlusion), the paper-style table, the
CPU ms/frame (process time, so a shared machine does not inflate it; run with
OMP_NUM_THREADS=1) from a cold start and warm-started (from the previous frame's estimate on a
smooth sequence, as a tracker would), the fraction of errors within one reported sigma, and the skeleton
estimator beside it when that is registered. Not run by the tests.

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_fit.py --n 30
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from poseflex_classic.estimators import FlexFrame, available, get_flex
from poseflex_classic.flex.eval.bench import parse_timing_args
from poseflex_classic.flex.eval.metrics import flex_errors_deg, format_flex_table, summarize_flex
from poseflex_classic.flex.eval.observability import determined_parameters
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator, fit_result_arrays
from poseflex_classic.flex.model.arm import PCCPose, canonical_array, wrap_angle
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.simulate import simulate_frames

CONDITIONS = (
    ("G3 clean", None),
    ("G3 + mask-noise", "mask-noise:0.5"),
    ("G3 + occlusion", "occlusion:0.5"),
)


def within_sigma(truth, q, s):
    """Fraction of finite errors with |error| <= sigma, per parameter (roll circular)."""
    t = canonical_array(truth)
    e = q - t
    e[:, -1] = wrap_angle(e[:, -1])
    ok = np.isfinite(e) & np.isfinite(s)
    return [float(np.mean(np.abs(e[ok[:, j], j]) <= s[ok[:, j], j])) for j in range(e.shape[1])]


def hidden_distal_bend(scene, truth, step_deg=10.0, tol_px=3):
    """Frames whose rendered mask does not change (within ``tol_px`` pixels) when the distal bend
    moves ``step_deg`` either way (clipped to the joint limit): the mask does not show it, and no
    estimator that sees only the mask can tell it within a range of at least twice the step."""
    det = determined_parameters(
        scene, truth, step_deg=step_deg, tol_px=tol_px, boundary_frac=0.0, params=[-3], require="either"
    )
    return ~det[:, -3]


def run(est, frames, repeat=1):
    """Results of the first pass and CPU ms/frame of every pass (the same frames each time)."""
    times, res = [], None
    for k in range(max(1, repeat)):
        t0 = time.process_time()
        out = [est.estimate(FlexFrame(f.name, mask=f.mask)) for f in frames]
        times.append(1000 * (time.process_time() - t0) / len(frames))
        if k == 0:
            res = out
    return res, times


def fmt_ms(times):
    """'min ms/frame (of n passes: ...)': the minimum is the least disturbed by other load."""
    if len(times) == 1:
        return f"{times[0]:.1f} ms/frame"
    return f"{min(times):.1f} ms/frame (least of {len(times)} passes: " + ", ".join(f"{t:.1f}" for t in times) + ")"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--only", choices=["clean", "mask-noise", "occlusion", "warm"], default=None,
                    help="run one condition only")
    ap.add_argument("--no-skeleton", action="store_true", help="do not run the skeleton beside the fit")
    ap.add_argument("--repeat", type=int, default=3, help="timed passes over the same frames (the least is printed)")
    args = parse_timing_args(ap)
    scene = default_scene()
    fit = SilhouetteFitEstimator(scene)
    others = {} if args.no_skeleton else {m: get_flex(m)(scene) for m in available("flex") if m == "skeleton"}
    for k, (label, corrupt) in enumerate(CONDITIONS):
        if args.only is not None and not label.endswith(args.only):
            continue
        frames = list(
            simulate_frames(scene, group="G3", n=args.n, seed=args.seed + k, corrupt=corrupt)
        )
        truth = np.array([f.pose.as_array() for f in frames])
        res, ms = run(fit, frames, args.repeat)
        q, s = fit_result_arrays(res, 4)
        print(format_flex_table(summarize_flex(truth, q), title=f"-- fit, {label} --"))
        print(f"cold: {fmt_ms(ms)}")
        counts = {st: sum(r.status == st for r in res) for st in dict.fromkeys(r.status for r in res)}
        print("status: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        frac = within_sigma(truth, q, s)
        print(
            "within 1 sigma (alpha beta gamma delta): " + " ".join(f"{100 * x:.0f}%" for x in frac)
        )
        med = np.nanmedian(s, axis=0)
        print("median sigma (deg): " + " ".join(f"{np.degrees(x):.2f}" for x in med))
        if corrupt is None:
            hidden = hidden_distal_bend(scene, truth)
            if hidden.any():
                acc = 100 * np.mean(flex_errors_deg(truth[~hidden], q[~hidden]) < 5.0, axis=0)
                print(
                    f"distal bend not shown by the mask (unchanged by +-10 deg) on {int(hidden.sum())} of "
                    f"{len(hidden)} frames; Acc5 on the other {int((~hidden).sum())}: "
                    + " ".join(f"{a:.1f}%" for a in acc)
                )
        for m, est in others.items():
            r2, ms2 = run(est, frames, args.repeat)
            q2, _ = fit_result_arrays(r2, 4)
            print(format_flex_table(summarize_flex(truth, q2), title=f"-- {m}, {label} --"))
            print(f"{m}: {fmt_ms(ms2)}")
            both = np.all(np.isfinite(q2), axis=1) & np.all(np.isfinite(q), axis=1)
            e_fit = flex_errors_deg(truth[both], q[both])
            e_oth = flex_errors_deg(truth[both], q2[both])
            fail = 180.0  # a failed frame counts as the worst roll error
            r_fit = np.where(np.all(np.isfinite(q), axis=1), flex_errors_deg(truth, np.nan_to_num(q))[:, -1], fail)
            r_oth = np.where(np.all(np.isfinite(q2), axis=1), flex_errors_deg(truth, np.nan_to_num(q2))[:, -1], fail)
            print(
                f"roll median on the {int(both.sum())} frames both estimate: fit {np.nanmedian(e_fit[:, -1]):.2f}, "
                f"{m} {np.nanmedian(e_oth[:, -1]):.2f} deg; over all frames, a failure counting 180 deg: "
                f"fit {np.median(r_fit):.2f}, {m} {np.median(r_oth):.2f} deg"
            )
        print()
    if args.only not in (None, "warm"):
        return
    # warm start: a smooth sequence, each frame started from the previous frame's estimate
    T = args.n
    tt = np.linspace(0, 1, T)
    poses = np.column_stack(
        [0.7 + 0.2 * np.sin(3 * tt), -0.3 + 0.3 * tt, 0.1 * np.cos(2 * tt), -1.0 + 1.5 * tt]
    )
    frames = list(simulate_frames(scene, poses=poses, seed=7))
    times, results = [], None
    for k in range(max(1, args.repeat)):
        out, prev = [], PCCPose.from_array(poses[0])
        t0 = time.process_time()
        for f in frames:
            r = fit.estimate(FlexFrame(f.name, mask=f.mask), init=prev)
            out.append(r)
            if r.has_pose:  # an uncertain or poor-fit pose is still the best start there is
                prev = r.pose
        times.append(1000 * (time.process_time() - t0) / T)
        if k == 0:
            results = out
    q, _ = fit_result_arrays(results, 4)
    print(format_flex_table(summarize_flex(poses, q), title="-- fit, warm-started sequence --"))
    cold_runs = sum(r.extras.get("starts", 0) > 1 for r in results)
    print(f"warm: {fmt_ms(times)} ({cold_runs} of {T} frames fell back to the cold path)")


if __name__ == "__main__":
    main()
