"""``poseflex calibrate``, ``poseflex undistort``, ``poseflex board`` and ``poseflex camera diff``.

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
    p.add_argument(
        "--uncertainty",
        default=None,
        metavar="FILE.csv",
        help="write the one-sigma projection uncertainty over the image here: columns x,y,sigma_px "
        "(px; the largest displacement in any direction, full covariance of the intrinsics, "
        "camera frame held fixed; inf where the lens model folds back) on a regular grid spanning "
        "the image (see --uncertainty-grid)",
    )
    p.add_argument(
        "--uncertainty-grid",
        default="40x30",
        metavar="COLSxROWS",
        help="grid of --uncertainty, at least 40x30 (default 40x30)",
    )
    p.add_argument(
        "--uncertainty-threshold",
        type=float,
        default=0.5,
        metavar="PX",
        help="name the region where the one-sigma projection uncertainty exceeds this in the "
        "report and the camera file, and warn when it reaches the central 90 %% (default 0.5)",
    )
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

    p = top.add_parser(
        "camera",
        help="work with camera files (compare two lens models)",
        description="Work with camera files.",
    )
    sub = p.add_subparsers(dest="kind", metavar="KIND")
    sub.required = True
    p = sub.add_parser(
        "diff",
        help="displacement between two lens models over the image (max, p95, map PNG)",
        formatter_class=fmt,
        description="The displacement between two lens models of one camera: for each pixel of "
        "a grid over the central part of the image, how far apart the two models put the same "
        "camera-frame ray (A's ray projected with B, the camera frame held fixed). Prints the "
        "max, p95 and median, px.\n\nExample:\n"
        "  poseflex camera diff cam_a.yaml cam_b.yaml --png diff.png",
    )
    p.add_argument("camera_a", metavar="A.yaml", help="camera file (ROS YAML, OpenCV YAML, JSON)")
    p.add_argument("camera_b", metavar="B.yaml", help="camera file of the same image size")
    p.add_argument("--png", default=None, help="write the displacement map here")
    p.add_argument(
        "--central",
        type=float,
        default=0.9,
        help="fraction of the image per axis the grid spans (default 0.9: the central 90 %%)",
    )
    p.add_argument("--grid", default="80x60", metavar="COLSxROWS", help="default 80x60")
    p.add_argument(
        "--fit-rotation",
        action="store_true",
        help="first turn the rays by the rotation that best aligns the models (as mrcal's "
        "projection_diff; for calibrations whose camera frames may differ)",
    )
    p.set_defaults(func=run_camera_diff)


def _grid(text: str, option: str, least=(2, 2)) -> tuple[int, int]:
    from poseflex_classic.cli import UsageError

    try:
        gx, gy = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"{option} must be COLSxROWS such as 40x30, got {text!r}") from None
    if gx < least[0] or gy < least[1]:
        raise UsageError(f"{option} must be at least {least[0]}x{least[1]}, got {text}")
    return gx, gy


def _check(args) -> None:
    from poseflex_classic.cli import UsageError

    if args.every < 1:
        raise UsageError(f"--every must be >= 1, got {args.every}")
    if args.subpix_window < 1:
        raise UsageError(f"--subpix-window must be >= 1, got {args.subpix_window}")
    if args.min_views < 2:
        raise UsageError(f"--min-views must be >= 2, got {args.min_views}")
    if not args.uncertainty_threshold > 0:
        raise UsageError(f"--uncertainty-threshold must be > 0, got {args.uncertainty_threshold}")
    _grid(args.uncertainty_grid, "--uncertainty-grid", (40, 30))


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
        uncertainty_threshold_px=args.uncertainty_threshold,
        rng=args.seed,
    )
    command = "poseflex " + " ".join(args.argv)
    calib.write_calibration(args.out, cal, format=fmt, command=command)
    if args.uncertainty:
        if cal.covariance is None:
            raise UsageError(f"{args.uncertainty}: no uncertainty: too few corners for the unknowns")
        umap = calib.projection_uncertainty(cal, grid=_grid(args.uncertainty_grid, "", (40, 30)))
        calib.write_uncertainty_csv(args.uncertainty, umap)
    need_text = not args.quiet or args.report_dir
    nxt = calib.suggest_next_view(cal) if need_text and cal.covariance is not None else None
    text = calib.format_report(cal, next_view=nxt) if need_text else ""
    if args.report_dir:
        out = Path(args.report_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.txt").write_text(text)
        calib.plot_report(cal, out, next_view=nxt)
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


def run_camera_diff(args) -> int:
    from poseflex_classic.cli import UsageError

    if not 0 < args.central <= 1:
        raise UsageError(f"--central must be in (0, 1], got {args.central}")
    grid = _grid(args.grid, "--grid")
    import calib

    a = calib.read_camera_file(args.camera_a)
    b = calib.read_camera_file(args.camera_b)
    if a.size != b.size:
        raise UsageError(
            f"{args.camera_b}: image size {b.width}x{b.height} differs from {args.camera_a}'s "
            f"{a.width}x{a.height}"
        )
    diff = calib.camera_difference(
        a, b, central=args.central, grid=grid, fit_rotation=args.fit_rotation
    )
    frame = "rotation fitted" if args.fit_rotation else "camera frame held fixed"
    print(
        f"displacement {args.camera_a} -> {args.camera_b} over the central "
        f"{100 * args.central:.0f} % ({grid[0]}x{grid[1]} grid, {frame}): "
        f"max {diff.max_px:.4f} px, p95 {diff.p95_px:.4f} px, median {diff.median_px:.4f} px"
    )
    if args.png:
        calib.plot_camera_diff(diff, args.png, title=f"{args.camera_a} vs {args.camera_b}")
        print(f"wrote {args.png}")
    return 0
