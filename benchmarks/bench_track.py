"""Benchmark of the tracker (method ``track``) against the per-frame fit on simulated sequences.

Sequences of ``--T`` frames at 30 fps (``poseflex_classic.flex.sim.sequence``) with 10 % whole frames lost,
20 % partly occluded and 10 % motion-blurred. Per parameter, median / mean error (degrees) and
Acc5 of: the per-frame ``fit`` (cold, every frame on its own), the online ``track``, and the
RTS-smoothed track; the fraction of frames with a finite estimate; CPU ms per frame
(``time.process_time``, rendering excluded). Targets (issue 5): every frame finite, the
worst-parameter median error <= 0.7 x the fit's on the same frames, <= 15 ms per frame.
Writes a plot of truth, per-frame fit and track for the first sequence to ``--plot``.

Lock statistics (issue 19), printed after the tables: on the frames where the per-frame fit is
within 2 deg on every parameter ("fit-good"), the share where the track is off by more than 5 deg
on some parameter and the longest run of such frames (over the fit-good frames in order); the
worst-parameter median on lost and partly occluded frames; the share of rows with a pose; the
share of errors within one reported sigma (all frames, all parameters). Targets: <= 1 %, <= 3
frames, <= 2 deg, every row, 60-75 %, <= 10 ms per frame.

With ``--random-scenes K`` the sequences (``--sequences`` per scene) are rendered on the random
scenes ``--scene-seed`` + 0..K-1 (:func:`~poseflex_classic.flex.sim.random_scene.random_scene`)
instead of the default scene; per-scene lines, then the pooled lock statistics.

    PYTHONPATH=. python benchmarks/bench_track.py --sequences 3 --T 150
    PYTHONPATH=. python benchmarks/bench_track.py --random-scenes 6 --scene-seed 2000 --sequences 2 --T 150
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


def sigmas(results, d=4):
    s = np.full((len(results), d), np.nan)
    for i, r in enumerate(results):
        if r.pose is not None and r.std is not None:
            s[i] = np.degrees(np.asarray(r.std, dtype=float))
    return s


def longest_run(flags) -> int:
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def lock_stats(e_fit, e_trk, sig, events, runs=None) -> dict:
    """The issue-19 statistics of one track (rows of all sequences pooled; see the module docstring).

    ``runs`` lists the per-sequence longest runs (a run never spans two sequences); computed
    from these rows as one sequence when None.
    """
    good = np.all(e_fit < 2.0, axis=1)  # NaN (failed fit) is not good
    worst = np.max(np.where(np.isfinite(e_trk), e_trk, np.inf), axis=1)
    off = good & (worst > 5.0)
    hard = np.isin(events, ("lost", "occluded"))
    fin = np.isfinite(e_trk) & np.isfinite(sig)
    return {
        "fit_good": int(good.sum()),
        "off": int(off.sum()),
        "off_share": float(off.sum() / max(good.sum(), 1)),
        "run": max(runs) if runs else longest_run(off[good]),
        "hard_median": float(np.max(np.nanmedian(e_trk[hard], axis=0))) if hard.any() else float("nan"),
        "posed": float(np.mean(np.all(np.isfinite(e_trk), axis=1))),
        "cover": float(np.mean(e_trk[fin] <= sig[fin])) if fin.any() else float("nan"),
    }


def lock_line(name, st) -> str:
    return (
        f"{name:<9} fit-good {st['fit_good']:5d}: track off >5 deg {st['off']:3d} ({100 * st['off_share']:.1f} %), "
        f"longest run {st['run']}; lost+occluded worst-param median {st['hard_median']:.2f} deg; "
        f"rows with a pose {100 * st['posed']:.1f} %; errors within 1 sigma {100 * st['cover']:.1f} %"
    )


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
    ap.add_argument("--random-scenes", type=int, default=0, help="K random scenes instead of the default one")
    ap.add_argument("--scene-seed", type=int, default=2000, help="first random scene's seed")
    ap.add_argument("--save", default="", help="with --random-scenes: write the pooled rows to this .npz")
    ap.add_argument("--pool", nargs="*", default=None, help="pool the lock statistics of saved .npz runs")
    args = parse_timing_args(ap)
    if args.pool:
        return pool_saved(args.pool)
    if args.random_scenes > 0:
        return random_main(args)
    scene = default_scene()
    fit = SilhouetteFitEstimator(scene)
    online = TrackingEstimator(scene)
    smooth = TrackingEstimator(scene, smooth=True, fit=online.fit)
    allerr = {"fit": [], "track": [], "smoothed": []}
    allsig = {"track": [], "smoothed": []}
    events, runs = [], {"track": [], "smoothed": []}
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
        events.append(plan.events)
        for name, r in (("track", r_trk), ("smoothed", r_smo)):
            allsig[name].append(sigmas(r))
            runs[name].append(lock_stats(allerr["fit"][-1], allerr[name][-1], allsig[name][-1], plan.events)["run"])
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
    ev = np.concatenate(events)
    print("-- lock (issue 19; targets <= 1 %, run <= 3, <= 2 deg, every row, 60-75 %) --")
    for name in ("track", "smoothed"):
        print(lock_line(name, lock_stats(err["fit"], err[name], np.vstack(allsig[name]), ev, runs[name])))


def pool_saved(paths):
    """The lock statistics of several ``--save`` runs pooled."""
    z = [np.load(p) for p in paths]
    ev = np.concatenate([x["events"] for x in z])
    e_fit = np.vstack([x["fit"] for x in z])
    print(f"pooled {len(paths)} runs, {len(ev)} frames")
    for j, name in enumerate(("track", "smoothed")):
        e = np.vstack([x[name] for x in z])
        st = lock_stats(e_fit, e, np.full_like(e, np.inf), ev, [int(r) for x in z for r in x["runs"][j]])
        st["cover"] = float(np.nanmean(np.concatenate([x[name + "_sig"] for x in z])))
        print(lock_line(name, st))


def random_main(args):
    """The lock statistics on random scenes (``--random-scenes``)."""
    from poseflex_classic.flex.sim.random_scene import random_scene

    names = ("track", "smoothed")
    pooled = {k: [] for k in ("fit", "events", *names, *(n + "_sig" for n in names))}
    runs = {n: [] for n in names}
    cpu = {"fit": 0.0, "track": 0.0, "smoothed": 0.0}
    n_frames = 0
    for j in range(args.random_scenes):
        scene_seed = args.scene_seed + j
        scene = random_scene(scene_seed, name=f"random-scene-{scene_seed}")
        d = scene.arm.n_segments + 2
        t0 = time.process_time()
        online = TrackingEstimator(scene)
        fit = online.fit  # its cold estimate is the per-frame fit (warm_accept_px only acts on warm starts)
        setup = time.process_time() - t0
        for k in range(args.sequences):
            seed = args.seed + k
            plan = plan_sequence(args.T, scene.arm.n_segments, seed=seed)
            frames = [FlexFrame(f.name, mask=f.mask) for f in simulate_sequence(scene, plan, seed=seed)]
            r_fit, t_fit = timed(lambda frames=frames, fit=fit: [fit.estimate(f) for f in frames])
            r_trk, t_trk = timed(lambda frames=frames, e=online: list(e.estimate_sequence(frames)))
            r_smo, t_smo = timed(lambda e=online: list(e.smoothed()))  # the same run's history, smoothed
            t_smo += t_trk
            e_fit = flex_errors_deg(plan.poses, arrays(r_fit, d))
            out = []
            for name, r, t in (("track", r_trk, t_trk), ("smoothed", r_smo, t_smo)):
                e, sg = flex_errors_deg(plan.poses, arrays(r, d)), sigmas(r, d)
                st = lock_stats(e_fit, e, sg, plan.events)
                runs[name].append(st["run"])
                pooled[name].append(np.max(e, axis=1, initial=-np.inf)[:, None])
                pooled[name + "_sig"].append(np.where(np.isfinite(e) & np.isfinite(sg), e <= sg, np.nan))
                cpu[name] += t
                inits = sum(x.extras.get("track") in ("init", "reinit") for x in r)
                out.append(f"{name} off {st['off']}/{st['fit_good']} run {st['run']} hard {st['hard_median']:.2f}")
            mf = [x.extras.get("misfit_px", np.nan) for x in r_trk]
            out.append(f"starts {inits}, median misfit {np.nanmedian(mf) / online.radius_px:.3f} radii")
            cpu["fit"] += t_fit
            pooled["fit"].append(np.max(e_fit, axis=1, initial=-np.inf)[:, None])
            pooled["events"].append(plan.events)
            n_frames += len(frames)
            print(
                f"scene {scene_seed} (n={scene.arm.n_segments}, set-up {setup:.0f} s CPU) sequence seed {seed}: "
                + "; ".join(out)
                + f"; track {1000 * t_trk / len(frames):.1f} ms/frame (CPU)",
                flush=True,
            )
    if args.save:  # the pooled rows, for pooling runs made in parallel (see pool_saved)
        np.savez(
            args.save,
            events=np.concatenate(pooled["events"]),
            runs=np.array([runs[n] for n in names]),
            **{k: np.vstack(pooled[k]) for k in ("fit", *names)},
            **{n + "_sig": np.concatenate([c.ravel() for c in pooled[n + "_sig"]]) for n in names},
        )
    ev = np.concatenate(pooled["events"])
    e_fit = np.vstack(pooled["fit"])
    n_seq = args.random_scenes * args.sequences
    print(f"\n{n_seq} sequences x {args.T} frames = {n_frames} frames on {args.random_scenes} random scenes")
    print("-- lock (issue 19; targets <= 1 %, run <= 3, <= 2 deg, every row, 60-75 %) --")
    for name in names:
        # worst-parameter errors pooled across scenes of different n: the statistics on (N, 1)
        e = np.vstack(pooled[name])
        cov = np.concatenate([c.ravel() for c in pooled[name + "_sig"]])
        st = lock_stats(e_fit, e, np.full_like(e, np.inf), ev, runs[name])
        st["cover"] = float(np.nanmean(cov))
        print(lock_line(name, st))
    print("CPU ms/frame: " + ", ".join(f"{k} {1000 * v / n_frames:.1f}" for k, v in cpu.items()) + " (target <= 10)")


if __name__ == "__main__":
    main()
