"""Benchmark of the tracker (method ``track``) against the per-frame fit on simulated sequences.

Sequences of ``--T`` frames at 30 fps (``poseflex_classic.flex.sim.sequence``) with 10 % whole frames lost,
20 % partly occluded and 10 % motion-blurred. Per parameter, median / mean error (degrees) and
Acc5 of: the per-frame ``fit`` (cold, every frame on its own), the online ``track``, and the
RTS-smoothed track; the fraction of frames with a finite estimate; CPU ms per frame
(``time.process_time``, rendering excluded). Targets (issue 5): every frame finite, the
worst-parameter median error <= 0.7 x the fit's on the same frames, <= 15 ms per frame.
Writes a plot of truth, per-frame fit and track for the first sequence to ``--plot``.

    PYTHONPATH=. python benchmarks/bench_track.py --sequences 3 --T 150
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.eval.bench import parse_timing_args
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.fit.estimator import SilhouetteFitEstimator
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.sequence import plan_sequence, simulate_sequence
from poseflex_classic.flex.track.estimator import TrackingEstimator
from poseflex_classic.flex.track.kalman import align_measurement

NAMES = ("alpha", "beta", "gamma", "delta")


def arrays(results, d=4):
    q = np.full((len(results), d), np.nan)
    for i, r in enumerate(results):
        if r.ok:
            q[i] = r.pose.as_array()
    return q


def timed(fn):
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def table(errs: dict, counts: dict) -> str:
    head = f"{'method':<10}" + "".join(f"{n + ' med/mean/Acc5':>24}" for n in NAMES) + f"{'finite':>9}"
    lines = [head]
    for name, e in errs.items():
        cells = []
        for j in range(e.shape[1]):
            v = e[:, j]
            f = v[np.isfinite(v)]
            a5 = 100 * np.sum(f < 5) / len(v)
            cells.append(f"{np.median(f):6.2f}/{np.mean(f):6.2f}/{a5:5.1f}%".rjust(24))
        lines.append(f"{name:<10}" + "".join(cells) + f"{counts[name]:>9.3f}")
    return "\n".join(lines)


def continuous(q, truth):
    """Estimates in the form and roll turn nearest the (continuous) truth, for plotting."""
    out = np.full_like(q, np.nan)
    for i, (z, t) in enumerate(zip(q, truth, strict=True)):
        if np.all(np.isfinite(z)):
            out[i] = align_measurement(z, t)[0]
    return out


def plot(path, plan, q_fit, q_trk, q_smo, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(plan.poses)) / plan.fps
    truth = plan.poses
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    labels = ("bend 1 (alpha)", "bend 2 (beta)", "yaw (gamma)", "roll (delta, unwrapped)")
    cf, ct, cs = (continuous(q, truth) for q in (q_fit, q_trk, q_smo))
    for j, ax in enumerate(axes):
        for k, ev in enumerate(plan.events):
            if ev != "clear":
                colour = {"lost": "0.75", "occluded": "#f3d9a4", "blur": "#cfe3f5"}[ev]
                ax.axvspan(t[k] - 0.5 / plan.fps, t[k] + 0.5 / plan.fps, color=colour, lw=0)
        ax.plot(t, np.degrees(truth[:, j]), "k-", lw=2.2, label="truth")
        ax.plot(t, np.degrees(cf[:, j]), ".", color="tab:red", ms=4, label="per-frame fit")
        ax.plot(t, np.degrees(ct[:, j]), "-", color="tab:blue", lw=1.2, label="track (online)")
        ax.plot(t, np.degrees(cs[:, j]), "--", color="tab:green", lw=1.2, label="track + RTS")
        ax.set_ylabel(labels[j] + "\n[deg]")
        lo, hi = np.degrees(truth[:, j].min()), np.degrees(truth[:, j].max())
        pad = max(10.0, 0.3 * (hi - lo))
        ax.set_ylim(lo - pad, hi + pad)
    axes[0].legend(loc="upper right", ncol=4, fontsize=8)
    axes[-1].set_xlabel("time [s]   (grey: frame lost, sand: partly occluded, blue: motion blur)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--T", type=int, default=150)
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--plot", default="docs/track.png")
    args = parse_timing_args(ap)
    scene = default_scene()
    fit = SilhouetteFitEstimator(scene)
    online = TrackingEstimator(scene)
    smooth = TrackingEstimator(scene, smooth=True, fit=online.fit)
    allerr = {"fit": [], "track": [], "smoothed": []}
    fit_ok_all = []
    cpu = {"fit": 0.0, "track": 0.0, "smoothed": 0.0}
    n_frames = 0
    for k in range(args.sequences):
        seed = args.seed + k
        plan = plan_sequence(args.T, scene.arm.n_segments, seed=seed)
        sims = list(simulate_sequence(scene, plan, seed=seed))
        frames = [FlexFrame(f.name, mask=f.mask) for f in sims]
        r_fit, t_fit = timed(lambda frames=frames: [fit.estimate(f) for f in frames])
        r_trk, t_trk = timed(lambda frames=frames: list(online.estimate_sequence(frames)))
        r_smo, t_smo = timed(lambda frames=frames: list(smooth.estimate_sequence(frames)))
        q = {"fit": arrays(r_fit), "track": arrays(r_trk), "smoothed": arrays(r_smo)}
        for name, t in (("fit", t_fit), ("track", t_trk), ("smoothed", t_smo)):
            cpu[name] += t
            allerr[name].append(flex_errors_deg(plan.poses, q[name]))
        fit_ok_all.append(np.all(np.isfinite(q["fit"]), axis=1))
        n_frames += len(frames)
        ev = {e: int(np.sum(plan.events == e)) for e in ("lost", "occluded", "blur")}
        print(
            f"sequence {k} (seed {seed}, {ev}): fit {1000 * t_fit / len(frames):.1f}, "
            f"track {1000 * t_trk / len(frames):.1f}, smoothed {1000 * t_smo / len(frames):.1f} ms/frame (CPU)"
        )
        if k == 0 and args.plot:
            plot(
                args.plot,
                plan,
                q["fit"],
                q["track"],
                q["smoothed"],
                f"Simulated sequence (seed {seed}, {args.T} frames at 30 fps): truth, per-frame fit, track",
            )
            print(f"wrote {args.plot}")
    err = {k: np.vstack(v) for k, v in allerr.items()}
    fit_ok = np.concatenate(fit_ok_all)
    counts = {k: float(np.mean(np.all(np.isfinite(e), axis=1))) for k, e in err.items()}
    print(f"\n{args.sequences} sequences x {args.T} frames = {n_frames} frames; errors in degrees")
    print("-- all frames (the fit has no estimate where it failed; its median is over its successes) --")
    print(table(err, counts))
    print("-- frames where the per-frame fit succeeded (same frames for all three) --")
    sub = {k: e[fit_ok] for k, e in err.items()}
    print(table(sub, {k: float(np.mean(np.all(np.isfinite(e), axis=1))) for k, e in sub.items()}))
    worst = {k: float(np.max(np.nanmedian(e, axis=0))) for k, e in sub.items()}
    print("\nworst-parameter median, same frames: " + ", ".join(f"{k} {v:.2f} deg" for k, v in worst.items()))
    print(
        f"ratio track/fit {worst['track'] / worst['fit']:.2f}, smoothed/fit {worst['smoothed'] / worst['fit']:.2f} "
        "(target <= 0.7)"
    )
    worst_all = {k: float(np.max(np.nanmedian(e, axis=0))) for k, e in err.items()}
    print(
        "worst-parameter median, all frames (fit over its successes): "
        + ", ".join(f"{k} {v:.2f} deg" for k, v in worst_all.items())
    )
    print(
        "CPU ms/frame: "
        + ", ".join(f"{k} {1000 * v / n_frames:.1f}" for k, v in cpu.items())
        + " (target <= 15 for track)"
    )
    print("fraction of frames with a finite estimate: " + ", ".join(f"{k} {v:.3f}" for k, v in counts.items()))


if __name__ == "__main__":
    main()
