"""How honest is the calibration's projection uncertainty, and how good is its next view?

Four parts, written to docs/calib_uncertainty.txt (``--out``):

1. Time of the uncertainty (covariance + 40x30 map) for 16 views of a 9x6 board.
2. Monte Carlo over corner noise on synthetic view sets (exact corners from
   ``project_points`` plus Gaussian noise): the fraction of 40x30 grid points where the true
   displacement (estimated lens vs truth, camera frame held fixed) is within 2 and 3 reported
   sigma. ``sigma`` is the largest one-sigma displacement in any direction, so a perfectly
   calibrated Gaussian is within k sigma at ``P(z1^2 + r z2^2 <= k^2)`` (``r`` the ratio of the
   2x2 covariance's eigenvalues): 86.5-95.4 % for k = 2, 98.9-99.7 % for k = 3. That "ideal"
   figure is computed at every grid point and averaged, next to the measured one, and the
   Mahalanobis test (``d^T C^-1 d`` against chi-square with 2 dof) is shown too.
3. Held-out exact renders (``render_board_view``, detector in the loop): poseflex calibrate vs
   plain ``cv2.calibrateCamera``, the displacement from the truth over the central 90 %, the
   share of the image grid within 3 sigma, and median sigma over median displacement.
4. The next view: from a poor starting set, the suggested view vs the best of 20 random views,
   each added with noisy corners and solved again; the share of trials where the suggestion
   lowers the largest sigma more.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_calib_uncertainty.py [--trials 300]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

import calib  # noqa: E402
from calib._render import PLACEABLE, board_inside, placeable_board_poses, random_board_poses, render_board_view  # noqa: E402
from poseflex_classic.camera import Camera, project_points  # noqa: E402

PAPER = Camera(
    [[1014.35, 0, 639.5], [0, 1014.35, 479.5], [0, 0, 1]],
    [-0.3184, 0.1718, -0.0086, 0.0024, 0.0],
    1280,
    960,
    "paper-1280",
)
MID = Camera.from_focal(720.0, 800, 600, dist=(-0.18, 0.08, 0.0005, -0.0004, -0.01), name="mid-800")
# 170 px of barrel distortion at the image corners, still monotonic there
STRONG = Camera.from_focal(400.0, 640, 480, dist=(-0.35, 0.12, 0.001, -0.001, -0.01), name="strong-640")

# name, camera, board, views, pose options, corner noise px
SETS = (
    ("paper-1280 16v 9x6", PAPER, "chessboard:9x6:25", 16, dict(fill=0.55, spread=0.5), 0.053),
    ("mid-800 14v 7x7", MID, "chessboard:7x7:20", 14, dict(fill=0.5, spread=0.6), 0.05),
    ("strong-640 10v centred", STRONG, "chessboard:7x5:20", 10, dict(fill=0.4, spread=0.3), 0.1),
    ("strong-640 6v centred", STRONG, "chessboard:7x5:20", 6, dict(fill=0.45, spread=0.35), 0.1),
    ("strong-640 16v spread", STRONG, "chessboard:7x5:20", 16, dict(fill=0.45, spread=0.8), 0.1),
)


def detections(camera, board, poses, noise_px, rng):
    rng = np.random.default_rng(rng)
    obj = board.object_points()
    out = []
    for i, T in enumerate(poses):
        uv = project_points(camera, obj, T) + rng.normal(0.0, noise_px, (obj.shape[0], 2))
        out.append(calib.Detection(f"v{i}", True, camera.size, uv, np.arange(len(obj)), "synthetic"))
    return out


def grid_uv(umap):
    xx, yy = np.meshgrid(umap.x_px, umap.y_px)
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def central_mask(umap, central=0.9):
    w, h = umap.size
    uv = grid_uv(umap)
    mx, my = (1 - central) / 2 * (w - 1), (1 - central) / 2 * (h - 1)
    return (uv[:, 0] >= mx) & (uv[:, 0] <= w - 1 - mx) & (uv[:, 1] >= my) & (uv[:, 1] <= h - 1 - my)


_IDEAL = {}


def ideal_coverage(r: np.ndarray, k: float) -> np.ndarray:
    """P(z1^2 + r z2^2 <= k^2) for standard normal z, by a table over r in [0, 1]."""
    if k not in _IDEAL:
        z = np.random.default_rng(0).standard_normal((2, 400_000))
        rs = np.linspace(0, 1, 101)
        _IDEAL[k] = (rs, np.array([np.mean(z[0] ** 2 + q * z[1] ** 2 <= k * k) for q in rs]))
    rs, p = _IDEAL[k]
    return np.interp(r, rs, p)


def score(cal, truth):
    umap = calib.projection_uncertainty(cal)
    uv = grid_uv(umap)
    d = calib.lens_displacement(cal.camera, truth, uv)
    n = np.linalg.norm(d, axis=1)
    s = umap.sigma_px.ravel()
    C = umap.cov_px2.reshape(-1, 2, 2)
    with np.errstate(invalid="ignore"):
        lam = np.linalg.eigvalsh(np.where(np.isfinite(C), C, 0.0))
    mapped = np.isfinite(s)  # where the estimated lens folds back it has no ray: sigma inf
    C = np.where(mapped[:, None, None], C, np.eye(2))
    lam = np.where(mapped[:, None], lam, 1.0)
    r = np.clip(lam[:, 0] / lam[:, 1], 0, 1)
    m2 = np.where(mapped, np.einsum("ni,nij,nj->n", d, np.linalg.inv(C), d), 0.0)
    n = np.where(mapped, n, 0.0)
    return dict(
        in2=n <= 2 * s,
        in3=n <= 3 * s,
        id2=ideal_coverage(r, 2.0),
        id3=ideal_coverage(r, 3.0),
        m95=m2 <= 5.991,
        m99=m2 <= 9.210,
        sigma=s,
        disp=n,
        folded=~mapped,
        central=central_mask(umap),
    )


def monte_carlo(trials: int, lines: list[str]) -> None:
    lines += [
        "== 2. Monte Carlo over corner noise (exact corners + Gaussian noise; 40x30 grid to the "
        "image edges; in brackets: the central 90 %) ==",
        f"{trials} noise draws per set, one fixed view set each; 'ideal' = a perfectly calibrated "
        "Gaussian with the reported 2x2 covariance",
        "",
        f"{'set':26s} {'cells':>5s} {'noise':>5s} {'in 2 sigma':>16s} {'ideal':>5s} "
        f"{'in 3 sigma':>16s} {'ideal':>5s} {'chi2 95%':>8s} {'chi2 99%':>8s} "
        f"{'med sigma':>9s} {'med |d|':>8s} {'p90 max|d|':>10s} {'folded':>6s}",
    ]
    for name, cam, spec, n, opts, noise in SETS:
        board = calib.parse_board(spec)
        poses = random_board_poses(cam, board, n, rng=2024, tilt=0.6, **opts)
        acc = {k: [] for k in ("in2", "in3", "id2", "id3", "m95", "m99", "sigma", "disp", "folded")}
        acc_c = {k: [] for k in ("in2", "in3")}
        maxd = []
        cells = None
        for t in range(trials):
            cal = calib.calibrate(detections(cam, board, poses, noise, rng=10_000 + t), board)
            if cells is None:
                counts = calib.grid_coverage(np.concatenate([v.uv_px for v in cal.views]), cam.size)
                cells = f"{np.count_nonzero(counts)}/{counts.size}"
            sc = score(cal, cam)
            for k in acc:
                acc[k].append(np.mean(sc[k]) if k not in ("sigma", "disp") else np.median(sc[k]))
            for k in acc_c:
                acc_c[k].append(np.mean(sc[k][sc["central"]]))
            maxd.append(sc["disp"][sc["central"]].max())
        m = {k: float(np.mean(v)) for k, v in acc.items()}
        mc = {k: float(np.mean(v)) for k, v in acc_c.items()}
        lines.append(
            f"{name:26s} {cells:>5s} {noise:5.3f} {100 * m['in2']:6.1f} ({100 * mc['in2']:5.1f}) % "
            f"{100 * m['id2']:5.1f} {100 * m['in3']:6.1f} ({100 * mc['in3']:5.1f}) % "
            f"{100 * m['id3']:5.1f} {100 * m['m95']:7.1f}% {100 * m['m99']:7.1f}% "
            f"{m['sigma']:9.3f} {m['disp']:8.3f} {np.percentile(maxd, 90):10.3f} "
            f"{100 * m['folded']:5.1f}%"
        )
        print(lines[-1], flush=True)
    lines += [
        "",
        "med sigma / med |d|: medians over the grid, averaged over draws; p90 max|d|: 90th "
        "percentile over draws of the largest true displacement in the central 90 %; folded: "
        "grid points where the estimated lens folds back (no ray: sigma inf, counted as within).",
        "",
    ]


def timing(lines: list[str]) -> None:
    board = calib.parse_board("chessboard:9x6:25")
    poses = random_board_poses(PAPER, board, 16, rng=2024, tilt=0.6, fill=0.55, spread=0.5)
    cal = calib.calibrate(detections(PAPER, board, poses, 0.053, rng=1), board)
    ts, tn = [], []
    for _ in range(20):
        t0 = time.perf_counter()
        cov = calib.intrinsics_covariance(cal)
        calib.projection_uncertainty(cal, covariance=cov)
        ts.append(time.perf_counter() - t0)
    for _ in range(3):
        t0 = time.perf_counter()
        calib.suggest_next_view(cal, covariance=cov)
        tn.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    calib.calibrate(detections(PAPER, board, poses, 0.053, rng=1), board)
    tc = time.perf_counter() - t0
    lines += [
        "== 1. Time (one thread) ==",
        f"uncertainty for 16 views of a 9x6 board (covariance + 40x30 map): median "
        f"{1000 * np.median(ts):.1f} ms, least {1000 * min(ts):.1f} ms of 20",
        f"next-view search: median {1000 * np.median(tn):.0f} ms of 3; whole calibrate() "
        f"(solve + outliers + uncertainty): {1000 * tc:.0f} ms",
        "",
    ]
    print("\n".join(lines[-4:]), flush=True)


def plain_opencv(dets, board, size):
    obj = [d.object_points(board).astype(np.float32) for d in dets if d.ok]
    img = [d.uv_px.astype(np.float32) for d in dets if d.ok]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    _, K, dist, _, _ = cv2.calibrateCamera(obj, img, size, None, None, flags=0, criteria=crit)
    return Camera(K, np.asarray(dist).ravel()[:5], size[0], size[1])


def parameter_error(cal, truth) -> tuple[float, dict]:
    """Mahalanobis distance of the intrinsics error under the reported covariance, and z-scores."""
    cov = cal.covariance
    est = np.concatenate([[cal.camera.fx, cal.camera.fy, cal.camera.cx, cal.camera.cy], cal.camera.dist])
    true = np.concatenate([[truth.fx, truth.fy, truth.cx, truth.cy], truth.dist])
    n = min(est.size, true.size)
    e = np.linalg.lstsq(cov.basis[:n], (est[:n] - true[:n]), rcond=None)[0]
    return float(e @ np.linalg.solve(cov.cov, e)), dict(zip(cov.names, e / np.sqrt(np.diag(cov.cov)), strict=True))


def renders(lines: list[str], seeds: int, mc: int) -> None:
    lines += [
        "== 3. Held-out exact renders (render_board_view: 3x3 supersampling, blur 0.7 px, noise "
        "2 gray levels; detector in the loop) ==",
        "(3x3, the renderer's default, since 2026-12-24: at 2x2 the rendered corners carried a deterministic "
        "aliasing error of 0.08 px rms that no noise model sees - the same corners without sensor noise "
        "correlate 0.99 with it, seed 2401 had 53 % of the grid within 3 sigma; at 3x3 it is 0.05 px and "
        "2401 has 100 %, but the error is still the render's, not noise, and mid-800 seed 2102 then has 56 %; "
        "a camera integrates over the whole pixel)",
        "displacement from the truth over the central 90 % (80x60 grid): camera frame held fixed "
        "[rotation fitted, as mrcal's projection_diff]",
        "",
    ]
    cases = (
        ("paper-1280 16v 9x6", PAPER, "chessboard:9x6:25", 16, dict(fill=0.55, spread=0.5), 2101),
        ("mid-800 14v 7x7", MID, "chessboard:7x7:20", 14, dict(fill=0.5, spread=0.6), 2102),
    )
    summary = []
    for (name, cam, spec, n, opts, seed0), k in ((c, k) for c in cases for k in range(seeds)):
        seed = seed0 + 100 * k
        name = f"{name} seed {seed}"
        board = calib.parse_board(spec)
        poses = random_board_poses(cam, board, n, rng=seed, tilt=0.6, **opts)
        t0 = time.perf_counter()
        dets = [
            calib.detect_board(render_board_view(cam, board, T, supersample=3, rng=seed + i), board, source=f"r{i}")
            for i, T in enumerate(poses)
        ]
        t_render = time.perf_counter() - t0
        cal = calib.calibrate(dets, board)
        cv_cam = plain_opencv(dets, board, cam.size)
        ours = calib.camera_difference(cam, cal.camera)
        ours_r = calib.camera_difference(cam, cal.camera, fit_rotation=True)
        theirs = calib.camera_difference(cam, cv_cam)
        theirs_r = calib.camera_difference(cam, cv_cam, fit_rotation=True)
        sc = score(cal, cam)
        m2, z = parameter_error(cal, cam)
        ratio = np.median(sc["sigma"]) / np.median(sc["disp"])
        # the same poses, exact corners plus Gaussian noise at the measured level: how often does
        # an honest sigma give this set's ratio of medians?
        mc_ratio, mc_in3 = [], []
        for t in range(mc):
            c2 = calib.calibrate(detections(cam, board, poses, cal.covariance.noise_px, rng=50_000 + t), board)
            s2 = score(c2, cam)
            mc_ratio.append(np.median(s2["sigma"]) / np.median(s2["disp"]))
            mc_in3.append(np.mean(s2["in3"]))
        mc_ratio, mc_in3 = np.array(mc_ratio), np.array(mc_in3)
        lines += [
            f"{name}: {sum(d.ok for d in dets)} of {n} views detected, RMS {cal.rms_px:.4f} px, "
            f"corner noise {cal.covariance.noise_px:.4f} px (render + detect {t_render:.0f} s)",
            f"  poseflex calibrate: max {ours.max_px:.3f} [{ours_r.max_px:.3f}] px, p95 {ours.p95_px:.3f} px",
            f"  plain OpenCV:       max {theirs.max_px:.3f} [{theirs_r.max_px:.3f}] px, "
            f"p95 {theirs.p95_px:.3f} px;  ratio ours/OpenCV {ours.max_px / theirs.max_px:.3f} "
            "(target <= 1.05)",
            f"  true displacement within 3 sigma at {100 * np.mean(sc['in3']):.1f} % of the 40x30 "
            f"grid (target >= 90 %), within 2 sigma {100 * np.mean(sc['in2']):.1f} %",
            f"  median sigma {np.median(sc['sigma']):.3f} px, median displacement "
            f"{np.median(sc['disp']):.3f} px: ratio {np.median(sc['sigma']) / np.median(sc['disp']):.2f}"
            " (target <= 3)",
            f"  intrinsics error against the reported covariance: Mahalanobis^2 {m2:.1f} (9 dof: "
            f"mean 9, 99 % below 21.7); z " + " ".join(f"{k} {v:+.2f}" for k, v in z.items()),
        ]
        if mc:
            lines.append(
                f"  Gaussian MC on these poses ({mc} draws, noise {cal.covariance.noise_px:.3f} px): ratio "
                f"median {np.median(mc_ratio):.2f}, 90th percentile {np.percentile(mc_ratio, 90):.2f}, "
                f"above 3 in {100 * np.mean(mc_ratio > 3):.0f} % of draws; within 3 sigma at under 90 % of "
                f"the grid in {100 * np.mean(mc_in3 < 0.9):.0f} % of draws"
            )
        print("\n".join(lines[-7:]), flush=True)
        summary.append(
            (
                name,
                ours.max_px / theirs.max_px,
                np.mean(sc["in3"]),
                ratio,
                m2,
                np.mean(mc_ratio > 3) if mc else np.nan,
                np.mean(mc_in3 < 0.9) if mc else np.nan,
            )
        )
    lines += [
        "",
        "summary (targets: <= 1.05, >= 90 %, <= 3; MC: share of Gaussian draws on the same poses with the "
        "ratio above 3, and with under 90 % within 3 sigma: how often an honest sigma misses each target):",
    ]
    lines += [
        f"  {n:32s} ours/OpenCV {r:.3f}  within 3 sigma {100 * f:5.1f} %  med sigma/med |d| {q:5.2f}  "
        f"Mahalanobis^2 {m2:5.1f}  MC {100 * p:3.0f} % / {100 * p3:3.0f} %"
        for n, r, f, q, m2, p, p3 in summary
    ]
    lines.append("")


def next_view_trials(trials: int, lines: list[str], seed0: int) -> None:
    lines += [
        "== 4. The next view: suggested vs the best of 20 random views ==",
        "each trial: a poor starting set (boards in the middle: spread 0.4), noisy corners; the "
        "suggested and each random view is added with noisy corners seen through the TRUE lens "
        "and the set solved again; score = largest sigma over the 40x30 grid after that solve "
        "(inf: the suggested board leaves the true image, or the new estimate folds back inside "
        "it). The best random view is picked with hindsight, by its actual score.",
        f"random views: placeable_board_poses, the space the search looks in ({PLACEABLE}: fill, "
        "tilt about x and y, spin about the optical axis; aimed anywhere; whole board inside the "
        "TRUE image by 6 px)",
        f"seeds: trial t uses {seed0}+t (start), +100000 (its noise), +200000 (random views), "
        "+300000 and +400000 (the added views' noise); the search's settings were chosen on "
        "seeds 3000-3039 (all three starts), not used here",
        "",
        f"{'start':34s} {'trials':>6s} {'wins':>5s} {'rate':>5s} {'by prediction':>13s} "
        f"{'median after/best':>17s} {'outside':>7s} {'median before':>13s} {'search s':>8s}",
    ]
    configs = (
        ("paper-1280 9x6, 8 views", PAPER, "chessboard:9x6:25", 8, 0.053),
        ("strong-640 7x5, 10 views", STRONG, "chessboard:7x5:20", 10, 0.1),
        ("strong-640 7x5, 6 views", STRONG, "chessboard:7x5:20", 6, 0.1),
    )
    total, total_wins = 0, 0
    why = {"search": 0, "nonlinear": 0, "outside": 0, "degenerate": 0}
    for name, cam, spec, n0, noise in configs:
        board = calib.parse_board(spec)
        wins, wins_pred, ratios, outside, before, tsearch = 0, 0, [], 0, [], []
        for t in range(trials):
            s = seed0 + t
            start = random_board_poses(cam, board, n0, rng=s, tilt=0.5, fill=0.45, spread=0.4)
            base = detections(cam, board, start, noise, rng=s + 100_000)
            cal = calib.calibrate(base, board)
            t0 = time.perf_counter()
            sugg = calib.suggest_next_view(cal)
            tsearch.append(time.perf_counter() - t0)
            rand = placeable_board_poses(cam, board, 20, rng=s + 200_000)

            def after(T, seed, base=base, board=board, cam=cam, noise=noise):
                c = calib.calibrate(base + detections(cam, board, [T], noise, rng=seed), board)
                return calib.projection_uncertainty(c).max_sigma_px

            if not board_inside(cam, board, sugg.T_cam_board, margin_px=0.0):
                outside += 1
                s_after = np.inf
            else:
                s_after = after(sugg.T_cam_board, s + 300_000)
            r_after = [after(T, s + 400_000 + i) for i, T in enumerate(rand)]
            win = s_after < min(r_after)
            wins += win
            pred = calib.predicted_max_sigma(cal, rand, covariance=cal.covariance)
            wins_pred += sugg.predicted_max_sigma_px < pred.min()
            if not win:
                if not np.isfinite(s_after):
                    why["outside"] += 1
                elif sugg.max_sigma_px > 10 * max(cam.size):
                    why["degenerate"] += 1
                elif sugg.predicted_max_sigma_px >= pred[int(np.argmin(r_after))]:
                    why["search"] += 1
                else:
                    why["nonlinear"] += 1
            ratios.append(s_after / min(r_after))
            before.append(sugg.max_sigma_px)
            print(
                f"{name} trial {t:2d}: before {sugg.max_sigma_px:8.3f} (predicted "
                f"{sugg.predicted_max_sigma_px:7.3f})  suggested {s_after:8.3f}  best random "
                f"{min(r_after):8.3f} (predicted {pred[int(np.argmin(r_after))]:7.3f})",
                flush=True,
            )
        total += trials
        total_wins += wins
        lines.append(
            f"{name:34s} {trials:6d} {wins:5d} {100 * wins / trials:4.0f}% {wins_pred:13d} "
            f"{np.median(ratios):17.2f} {outside:7d} {np.median(before):10.2f} px {np.median(tsearch):8.1f}"
        )
    lines += [
        f"{'all':34s} {total:6d} {total_wins:5d} {100 * total_wins / total:4.0f}%  (target >= 80 %)",
        "by prediction: trials where the suggestion's predicted largest sigma is below every random "
        "view's (same linear model); median after/best: largest sigma after the suggested view "
        "over that after the best random one; search s: median time of suggest_next_view.",
        f"losses: {why['search']} where the best random view was also predicted better (the search "
        f"missed it), {why['nonlinear']} where the suggestion was predicted better but did worse "
        f"once solved again (the linear prediction), {why['outside']} where the suggested board "
        f"left the true image, {why['degenerate']} from a degenerate start (largest sigma over 10 "
        "image widths: the linear model means nothing there).",
        "",
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=300, help="Monte Carlo noise draws per set")
    ap.add_argument("--view-trials", type=int, default=30, help="next-view trials per start")
    ap.add_argument("--out", default=str(ROOT / "docs" / "calib_uncertainty.txt"))
    ap.add_argument("--skip-renders", action="store_true")
    ap.add_argument("--render-seeds", type=int, default=4, help="held-out render sets per case")
    ap.add_argument("--render-mc", type=int, default=60, help="Gaussian draws on each render set's poses")
    ap.add_argument("--view-seed", type=int, default=7000, help="first seed of the next-view trials")
    ap.add_argument("--skip-mc", action="store_true")
    args = ap.parse_args()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    lines = [
        "Projection uncertainty of poseflex calibrate: honesty and the next view",
        f"produced by: python benchmarks/bench_calib_uncertainty.py {' '.join(sys.argv[1:])}",
        f"commit {commit}, {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}, OpenCV {cv2.__version__}",
        "",
    ]
    timing(lines)
    if not args.skip_mc:
        monte_carlo(args.trials, lines)
    if not args.skip_renders:
        renders(lines, args.render_seeds, args.render_mc)
    next_view_trials(args.view_trials, lines, args.view_seed)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
