"""``poseflex simulate|estimate|evaluate markers``: the serial arm with ArUco markers (SPEC 4-6)."""

from __future__ import annotations

import sys


def register(top, groups) -> None:
    p = groups["simulate"].add_parser(
        "markers",
        help="render a serial-arm marker dataset with ground-truth joints.csv",
        description="Render the serial arm with its ArUco markers (lens distortion, noise, blur) "
        "along one of the paper's experiments (j1, j2, j3: one joint swept) or random poses.",
    )
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument(
        "--experiment",
        default="random",
        choices=("j1", "j2", "j3", "random", "all"),
        help="trajectory; 'all' writes OUT/j1, OUT/j2, OUT/j3 (default: random)",
    )
    p.add_argument("--n", type=int, default=30, help="frames per experiment (default 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same images)")
    p.add_argument(
        "--marker-size", type=float, default=10.0, help="marker side, mm, >= 10 (default 10)"
    )
    p.add_argument(
        "--distance", type=float, default=700.0, help="camera distance, mm (default 700)"
    )
    p.add_argument(
        "--noise", type=float, default=2.0, help="pixel noise sigma, grey levels (default 2)"
    )
    p.add_argument("--blur", type=float, default=0.6, help="Gaussian blur sigma, px (default 0.6)")
    p.add_argument(
        "--known-base",
        action="store_true",
        help="write T_cam_base into robot.yaml (default: estimated from the base markers)",
    )
    p.add_argument(
        "--markers-fraction",
        type=float,
        default=1.0,
        help="share of frames with the markers visible, the rest show the bare arm "
        "(training images for the CNN; default 1)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run_simulate)

    p = groups["estimate"].add_parser(
        "markers",
        help="estimate joint angles of a serial-arm marker dataset",
        description="Detect the ArUco markers of each image and estimate the joint angles; writes "
        "frame,q_1..q_n,ee_x,ee_y,ee_z,markers,status (failed frames keep their row).",
    )
    p.add_argument("dataset", nargs="+", metavar="DATASET", help="folder with robot.yaml and images/; several with --out-dir")
    p.add_argument(
        "--method", default="chain", help="chain (default), per-marker, or cnn (the CNN+MLP baseline)"
    )
    p.add_argument(
        "--weights",
        default=None,
        help="trained weights for a learned method (cnn: from 'poseflex train cnn'; "
        "default: the weights shipped with the package)",
    )
    p.add_argument("--out", default=None, help="CSV file (default: standard output)")
    p.add_argument(
        "--refine",
        default="edges",
        choices=("edges", "subpix", "none", "contour", "apriltag"),
        help="corner refinement (default edges: subpix, then a line fit to the border edges)",
    )
    p.add_argument(
        "--per-frame-base",
        action="store_true",
        help="where robot.yaml lacks T_cam_base, measure it in every frame (a moving camera) "
        "instead of once for the sequence (default: a fixed camera)",
    )
    from ._flex import add_batch_arguments

    add_batch_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run_estimate)

    p = groups["evaluate"].add_parser(
        "markers",
        help="compare marker estimates with ground truth (paper Tables 5-6)",
        description="Per joint MSE, MAE, R^2 (degrees) and end-effector error mean/std (mm).",
    )
    p.add_argument("--truth", required=True, help="joints.csv")
    p.add_argument("--pred", required=True, help="estimate CSV")
    p.add_argument("--robot", default=None, help="robot.yaml (default: beside the truth file)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.set_defaults(func=run_evaluate)


def _provenance(args) -> dict:
    import datetime as dt

    from .._version import __version__

    return {
        "tool": f"poseflex-classic {__version__}",
        "command": "poseflex " + " ".join(getattr(args, "argv", [])),
        "time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }


def run_simulate(args) -> int:
    from . import UsageError

    if args.n < 1:
        raise UsageError(f"--n must be >= 1, got {args.n}")
    if args.marker_size < 10.0:
        raise UsageError(f"--marker-size must be >= 10 mm, got {args.marker_size}")
    if args.distance <= 100.0:
        raise UsageError(f"--distance must be > 100 mm, got {args.distance}")
    if args.noise < 0 or args.blur < 0:
        raise UsageError("--noise and --blur must be >= 0")
    if not 0.0 <= args.markers_fraction <= 1.0:
        raise UsageError(f"--markers-fraction must be in [0, 1], got {args.markers_fraction}")
    from pathlib import Path

    import numpy as np

    from ..markers.dataset import simulate_dataset

    out = Path(args.out)
    exps = ("j1", "j2", "j3") if args.experiment == "all" else (args.experiment,)
    seeds = np.random.SeedSequence(args.seed).spawn(len(exps))
    for exp, ss in zip(exps, seeds, strict=True):
        folder = out / exp if args.experiment == "all" else out
        simulate_dataset(
            folder,
            experiment=exp,
            n=args.n,
            marker_size=args.marker_size,
            distance=args.distance,
            known_base=args.known_base,
            noise_sigma=args.noise,
            blur_sigma=args.blur,
            markers_fraction=args.markers_fraction,
            rng=np.random.default_rng(ss),
            provenance=_provenance(args),
            progress=not args.no_progress,
        )
        print(f"wrote {folder} ({args.n} frames, {exp})", file=sys.stderr)
    return 0


def run_estimate(args) -> int:
    import inspect
    from pathlib import Path

    from ..estimators import get_markers
    from ..markers.dataset import iter_frames, write_estimate_csv
    from ..markers.robot import read_robot
    from . import InputError, UsageError

    cls = get_markers(args.method)
    options = {"refine": args.refine, "static_base": not args.per_frame_base}
    if "weights" in inspect.signature(cls).parameters:
        if args.weights is not None:
            options["weights"] = args.weights
    elif args.weights is not None:
        raise UsageError(f"--weights is not used by --method {args.method}")
    from ._flex import run_batch_command, single_input

    if args.out_dir is not None:
        return run_batch_command(args, "markers", options)
    args.dataset = single_input(args)
    robot = read_robot(Path(args.dataset))
    names, frames = iter_frames(args.dataset)
    try:
        est = cls(robot, **options)
    except ImportError as exc:  # an optional extra (torch) that is not installed
        raise UsageError(str(exc).splitlines()[0]) from None
    except ValueError as exc:  # unreadable weights, or weights for another robot
        raise InputError(str(exc).splitlines()[0]) from None
    from .._threads import one_thread

    results = est.estimate_sequence(frames)
    if not args.no_progress:
        from tqdm import tqdm

        results = tqdm(results, total=len(names), desc=f"estimate {args.method}", unit="frame")
    with one_thread():  # the same arithmetic as a batch on Dask workers
        results = list(results)
    if args.out:
        with open(args.out, "w", newline="") as fh:
            write_estimate_csv(fh, names, results, robot.n_joints)
    else:
        write_estimate_csv(sys.stdout, names, results, robot.n_joints)
    ok = sum(r.ok for r in results)
    print(f"{ok}/{len(results)} frames ok", file=sys.stderr)
    return 0


def run_evaluate(args) -> int:
    import json
    from pathlib import Path

    import numpy as np

    from ..markers.dataset import read_estimate_csv, read_joints_csv
    from ..markers.metrics import format_table, joint_metrics
    from ..markers.robot import read_robot

    frames, q_true = read_joints_csv(args.truth)
    pred = read_estimate_csv(args.pred)
    if pred["q"].shape[1] != q_true.shape[1]:
        raise ValueError(f"{args.pred}: {pred['q'].shape[1]} joints, truth has {q_true.shape[1]}")
    index = {f: k for k, f in enumerate(pred["frame"])}
    missing = [f for f in frames if f not in index]
    q_pred = np.full_like(q_true, np.nan)
    ee_pred = np.full((len(frames), 3), np.nan)
    for k, f in enumerate(frames):
        if f in index:
            q_pred[k] = pred["q"][index[f]]
            ee_pred[k] = pred["ee"][index[f]]
    robot_path = Path(args.robot) if args.robot else Path(args.truth).parent / "robot.yaml"
    ee_true = None
    if robot_path.exists():
        robot = read_robot(robot_path)
        ee_true = robot.ee_position(q_true)
    m = joint_metrics(q_true, q_pred, ee_true, ee_pred if ee_true is not None else None)
    m["missing_rows"] = len(missing)
    statuses: dict[str, int] = {}
    for s in pred["status"]:
        if s != "ok":
            statuses[s] = statuses.get(s, 0) + 1
    m["failed_status"] = statuses
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        print(format_table({Path(args.pred).name: m}, title=f"{args.pred} vs {args.truth}"))
        if statuses:
            print("failed: " + ", ".join(f"{k} x{v}" for k, v in sorted(statuses.items())))
        if missing:
            print(f"{len(missing)} truth frames have no estimate row (counted as failed)")
    return 0
