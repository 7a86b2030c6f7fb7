"""``poseflex bench`` section ``markers``: the serial-arm paper's experiments on our simulator.

Two set-ups: 22 mm markers at 60 cm (our target: joint MAE <= 0.5 deg, end effector <= 1.5 mm)
and the paper's 10 mm markers at 70 cm (target: MAE <= 1.5 deg). Each runs the paper's three
experiments (joint 1, 2, 3 swept alone) and random poses, with ``T_cam_base`` not given
(measured from the base markers, the camera fixed over a sequence). Both methods are reported,
the chain fit and the paper's per-marker relative rotations, with the paper's figures beside
them, and the time per 1280x960 frame and the corner accuracy of each detector refinement.

Timing: each estimator is built once per set-up and run on one frame before it is timed, so
the ms/frame in the tables is the per-frame cost on a warm estimator (the base pose still
measured once per sequence, as a user's run does); the one-time set-up (building the detector,
the first frame) is listed apart, with the machine and its thread counts (:func:`machine_summary`).
"""

from __future__ import annotations

import time

import numpy as np

from .dataset import EXPERIMENTS, trajectory
from .detect import detect_markers, make_detector, refine_corners_edges, select_markers
from .estimator import ChainEstimator, MarkerFrame, PerMarkerEstimator
from .metrics import format_table, joint_metrics
from .render import MarkerRenderer
from .robot import default_robot

__all__ = ["machine_summary", "markers_section"]

SETUPS = (("22 mm markers at 60 cm", 22.0, 600.0), ("10 mm markers at 70 cm (paper)", 10.0, 700.0))


def machine_summary(*, torch_threads: int | None = None) -> str:
    """One line naming the machine: OS, CPU model and count, load, OpenCV's (and torch's) threads."""
    import os
    import platform

    import cv2

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    load = f", load {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    line = (
        f"machine: {platform.system()} {platform.machine()}, {cpu}, {os.cpu_count()} CPUs{load}; "
        f"OpenCV {cv2.getNumThreads()} threads"
    )
    if torch_threads is not None:
        line += f", torch {torch_threads} threads"
    return line


def _render(robot, experiment, n, rng, progress, label):
    renderer = MarkerRenderer(robot)
    q = np.clip(trajectory(experiment, n, rng=rng), robot.q_min, robot.q_max)
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"render {label} {experiment}", unit="frame", leave=False)
    frames = [MarkerFrame(f"{k:05d}", renderer.render(q[k], rng=rng)) for k in it]
    return q, frames


def _metrics(robot, q, results):
    qp = np.array([r.q if r.ok else np.full(robot.n_joints, np.nan) for r in results])
    ep = np.array([r.ee if r.ok else np.full(3, np.nan) for r in results])
    return joint_metrics(q, qp, robot.ee_position(q), ep)


def _corner_errors(robot, q, frames, refine):
    det = make_detector(robot.dictionary, refine="subpix" if refine == "edges" else refine)
    from ..camera import project_points

    errs, n = [], 0
    for qk, f in zip(q, frames, strict=True):
        d = select_markers(detect_markers(f.image, det), robot.marker_ids)
        C = d.corners
        if refine == "edges":
            for _ in range(2):
                C = refine_corners_edges(f.image, C, robot.camera)
        L = robot.fkine_links(qk)
        n += len(d)
        for i, c in zip(d.ids, C, strict=True):
            m = robot.marker(int(i))
            P = (L[m.link] @ np.c_[m.corners, np.ones(4)].T).T[:, :3]
            errs.append(np.linalg.norm(project_points(robot.camera, P, robot.T_cam_base) - c, axis=1))
    e = np.concatenate(errs) if errs else np.full(1, np.nan)
    return n, float(np.median(e)), float(np.percentile(e, 90))


def markers_section(*, n=None, seed=0, quick=False, progress=True) -> str:
    """Run the marker benchmark and return its text."""
    n = n or (6 if quick else 40)
    rng = np.random.default_rng(seed)
    out = [
        "== Serial arm from ArUco markers (paper Tables 5-6 style; T_cam_base from base markers) ==",
        machine_summary(),
    ]
    timing = []
    for label, size, dist in SETUPS:
        truth_robot = default_robot(size, dist, known_base=True)
        robot = truth_robot.replace(T_cam_base=None)
        summary = {}
        estimators = {}
        for exp in EXPERIMENTS:
            q, frames = _render(truth_robot, exp, n, rng, progress, label)
            if not estimators:  # built once per set-up, warmed on one frame: the one-time cost apart
                for name, cls in (("chain fit", ChainEstimator), ("per-marker", PerMarkerEstimator)):
                    t0 = time.perf_counter()
                    est = cls(robot)
                    t1 = time.perf_counter()
                    list(est.estimate_sequence(frames[:1]))
                    t2 = time.perf_counter()
                    estimators[name] = est
                    timing.append(
                        f"{label}: {name} set-up: build {1000 * (t1 - t0):.1f} ms, first frame "
                        f"{1000 * (t2 - t1):.1f} ms (then per frame: the tables' ms/f)"
                    )
            rows = {}
            for name, est in estimators.items():
                t0 = time.perf_counter()
                results = list(est.estimate_sequence(frames))
                dt = (time.perf_counter() - t0) / len(frames)
                rows[f"{name} [{1000 * dt:.0f} ms/f]"] = _metrics(robot, q, results)
                summary.setdefault(name, []).append(rows[f"{name} [{1000 * dt:.0f} ms/f]"])
            paper = exp == EXPERIMENTS[-1]
            title = f"-- {label}, experiment {exp} ({n} frames) --"
            out += ["", format_table(rows, title=title, paper=paper)]
            if exp == "random":
                # per-frame cost with the base pose known (calibrated camera), and detection alone
                est = ChainEstimator(truth_robot)
                det = est.detector
                ts, td = [], []
                for f in frames:
                    t0 = time.perf_counter()
                    detect_markers(f.image, det)
                    td.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    est.safe_estimate(f)
                    ts.append(time.perf_counter() - t0)
                free = ChainEstimator(robot, static_base=False)
                tf = []
                for f in frames:
                    t0 = time.perf_counter()
                    free.safe_estimate(f)
                    tf.append(time.perf_counter() - t0)
                timing.append(
                    f"{label}: detection {1000 * np.median(td):.1f} ms, chain fit per frame "
                    f"(base known) {1000 * np.median(ts):.1f} ms, (base free, from its markers) "
                    f"{1000 * np.median(tf):.1f} ms (medians per 1280x960 frame)"
                )
                refs = []
                for refine in ("none", "subpix", "contour", "edges") + (() if quick else ("apriltag",)):
                    k, med, p90 = _corner_errors(truth_robot, q[:6], frames[:6], refine)
                    refs.append(f"{refine} {k} markers, median {med:.2f} px, p90 {p90:.2f} px")
                timing.append(f"  corner error vs truth, {label}: " + "; ".join(refs))
        out.append("")
        out.append(f"-- {label}: mean over experiments --")
        for name, ms in summary.items():
            mae = np.nanmean([[j["mae_deg"] for j in m["joints"]] for m in ms], axis=0)
            ee = np.nanmean([m["ee_mean_mm"] for m in ms])
            failed = sum(m["failed"] for m in ms)
            frames_total = sum(m["frames"] for m in ms)
            out.append(
                f"{name:<12} MAE deg "
                + " ".join(f"{v:.3f}" for v in mae)
                + f"   EE mean {ee:.2f} mm   failed {failed}/{frames_total}"
            )
    out += ["", "-- time and corners --", *timing]
    return "\n".join(out)
