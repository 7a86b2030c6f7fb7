"""``poseflex calibrate``, ``poseflex undistort`` and ``poseflex board``.

Arguments are parsed before the heavy imports; each handler maps to one library call.
"""

from __future__ import annotations

import argparse

BOARD_HELP = (
    "board spec: chessboard:COLSxROWS:SQUARE_MM (inner corners, as OpenCV counts them, e.g. "
    "chessboard:9x6:25) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy] (squares, e.g. "
    "charuco:5x7:40:20:DICT_6X6_250; 'legacy' selects OpenCV's pre-4.6 layout, which differs for "
    "an even number of rows)"
)


def register(top, groups) -> None:
    fmt = argparse.RawDescriptionHelpFormatter
    p = top.add_parser(
        "calibrate",
        help="calibrate a camera from chessboard or ChArUco images",
        formatter_class=fmt,
        description="Calibrate a camera from images of a chessboard or ChArUco board (files, "
        "folders or videos) and write a camera file.\n\nExample:\n"
        "  poseflex calibrate imgs/ --board chessboard:9x6:25 --out camera.yaml --report-dir r/",
    )
    p.add_argument("images", nargs="+", help="image files, folders of images, or videos")
    p.add_argument("--board", required=True, help=BOARD_HELP)
    p.add_argument(
        "--out", default="camera.yaml", help="camera file to write (default camera.yaml)"
    )
    p.add_argument(
        "--format",
        choices=("ros", "opencv", "json"),
        default=None,
        help="file format: ROS camera_info YAML (default), OpenCV FileStorage YAML, or JSON "
        "(default: json for a .json --out, else ros)",
    )
    p.add_argument(
        "--detector",
        choices=("auto", "classic", "sb"),
        default="auto",
        help="chessboard detector: classic (findChessboardCorners + cornerSubPix), sb "
        "(findChessboardCornersSB), or classic then sb where it fails (auto, default)",
    )
    p.add_argument(
        "--subpix-window", type=int, default=5, help="cornerSubPix winSize (half side, default 5)"
    )
    p.add_argument("--every", type=int, default=1, help="use every k-th frame of a video")
    p.add_argument(
        "--model",
        default="opencv",
        help="distortion terms to free: opencv (k1,k2,p1,p2,k3; default), rational, none, a "
        "list such as k1,k2,p1,p2, or auto (chosen by cross-validation on held-out views)",
    )
    p.add_argument("--fix-aspect-ratio", action="store_true", help="keep fx/fy fixed (flag 2)")
    p.add_argument(
        "--release-object",
        action="store_true",
        help="also refine the board points (calibrateCameraRO; chessboards only)",
    )
    p.add_argument("--drop-outliers", action="store_true", help="solve again without outliers")
    p.add_argument("--min-views", type=int, default=3, help="fewest usable views (default 3)")
    p.add_argument("--name", default="camera", help="camera name written to the file")
    p.add_argument("--report-dir", default=None, help="write report.txt and PNG plots here")
    p.add_argument("--seed", type=int, default=0, help="seed of the cross-validation split")
    p.add_argument("--quiet", action="store_true", help="print no report")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run_calibrate)

    p = top.add_parser(
        "undistort",
        help="undistort images with a camera file",
        description="Undistort images (files or folders) with a camera file and write them to "
        "--out. --alpha 0 keeps only valid pixels, 1 keeps every source pixel.",
    )
    p.add_argument("images", nargs="+", help="image files or folders")
    p.add_argument("--camera", required=True, help="camera file (ROS YAML, OpenCV YAML or JSON)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--alpha", type=float, default=0.0, help="free scaling in [0, 1] (default 0)")
    p.add_argument(
        "--new-camera",
        default=None,
        help="camera file whose K is the new camera matrix (overrides --alpha)",
    )
    p.add_argument("--write-camera", default=None, help="write the undistorted camera here")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run_undistort)

    p = top.add_parser(
        "board",
        help="write a printable calibration board (PNG, PDF, description)",
        description="Write a printable chessboard or ChArUco board at true scale: OUT.png, "
        "OUT.pdf (page size = board + margins) and OUT.yaml, the board description.",
    )
    p.add_argument("--board", required=True, help=BOARD_HELP)
    p.add_argument("--out", required=True, help="output path without suffix (e.g. board)")
    p.add_argument("--dpi", type=int, default=300, help="PNG resolution (default 300)")
    p.add_argument("--margin-mm", type=float, default=10.0, help="white margin (default 10)")
    p.set_defaults(func=run_board)


def _check(args) -> None:
    from poseflex_classic.cli import UsageError

    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    if args.subpix_window < 1:
        raise UsageError(f"--subpix-window must be >= 1, got {args.subpix_window}")
    if args.min_views < 2:
        raise UsageError(f"--min-views must be >= 2, got {args.min_views}")


def run_calibrate(args) -> int:
    import sys
    from pathlib import Path

    from poseflex_classic.cli import UsageError

    _check(args)
    import calib

    board = calib.parse_board(args.board)
    model = args.model
    if model.strip().lower() != "auto":
        calib.parse_model(model)  # fail early on a bad --model
    missing = [s for s in args.images if not Path(s).exists()]
    if missing and len(missing) == len(args.images):
        raise UsageError(f"{missing[0]}: no such file or folder")
    fmt = args.format or ("json" if args.out.lower().endswith(".json") else "ros")
    import cv2

    dets = calib.detect_sources(
        args.images,
        board,
        detector=args.detector,
        subpix_window=args.subpix_window,
        every=args.every,
        progress=not args.no_progress,
    )
    for d in dets:
        if not d.ok and d.reason == "unreadable":
            print(f"poseflex: warning: {d.source}: unreadable, skipped", file=sys.stderr)
    cal = calib.calibrate(
        dets,
        board,
        model=model,
        extra_flags=cv2.CALIB_FIX_ASPECT_RATIO if args.fix_aspect_ratio else 0,
        release_object=args.release_object,
        drop_outliers=args.drop_outliers,
        min_views=args.min_views,
        name=args.name,
        rng=args.seed,
    )
    command = "poseflex " + " ".join(args.argv)
    calib.write_calibration(args.out, cal, format=fmt, command=command)
    text = calib.format_report(cal)
    if args.report_dir:
        out = Path(args.report_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.txt").write_text(text)
        calib.plot_report(cal, out)
    if not args.quiet:
        print(calib.summarize_detections(dets))
        print(text, end="")
    for w in cal.warnings:
        print(f"poseflex: warning: {w}", file=sys.stderr)
    return 0


def run_undistort(args) -> int:
    from poseflex_classic.cli import UsageError

    if not 0.0 <= args.alpha <= 1.0:
        raise UsageError(f"--alpha must be in [0, 1], got {args.alpha}")
    import calib

    camera = calib.read_camera_file(args.camera)
    new_K = calib.read_camera_file(args.new_camera).K if args.new_camera else None
    written, new_camera = calib.undistort_files(
        args.images,
        camera,
        args.out,
        alpha=args.alpha,
        new_K=new_K,
        progress=not args.no_progress,
    )
    if args.write_camera:
        calib.write_calibration(
            args.write_camera, new_camera, command="poseflex " + " ".join(args.argv)
        )
    print(f"wrote {len(written)} undistorted images to {args.out}")
    return 0


def run_board(args) -> int:
    from poseflex_classic.cli import UsageError

    if args.dpi < 50:
        raise UsageError(f"--dpi must be >= 50, got {args.dpi}")
    if args.margin_mm < 0:
        raise UsageError(f"--margin-mm must be >= 0, got {args.margin_mm}")
    import calib

    board = calib.parse_board(args.board)
    paths = calib.write_board(args.out, board, dpi=args.dpi, margin_mm=args.margin_mm)
    for p in paths:
        print(p)
    return 0
