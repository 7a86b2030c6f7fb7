"""``poseflex bench``: every registered estimator on the built-in synthetic data.

Sections are looked up in ``BENCH_SECTIONS`` (name -> ``"module:function"``); each function takes
keyword arguments ``n`` (frames per group, None for its default), ``seed``, ``quick`` and
``progress`` and returns the text it prints (paper-style tables). Later issues add sections.

``--scenes K`` runs the flexible-arm section on K random scenes instead of the default scene
(:func:`poseflex_classic.flex.eval.scenes.scenes_section`, scene seeds ``--scene-seed`` + 0..K-1);
the other sections are unchanged, and without ``--scenes`` so is the flexible-arm one.
"""

from __future__ import annotations

import importlib
import sys
import time

SCENES_SECTION = "poseflex_classic.flex.eval.scenes:scenes_section"  # flex with --scenes
SCENE_SEED = 1000  # the default base seed of the random scenes (flex.eval.scenes.SCENE_SEED)

BENCH_SECTIONS: dict[str, str] = {
    "flex": "poseflex_classic.flex.eval.bench:flex_section",
    "markers": "poseflex_classic.markers.bench:markers_section",
    "cnn": "poseflex_classic.cnn.bench:cnn_section",  # a one-line note without torch
    "table4": "poseflex_classic.flex.eval.table4:table4_section",  # environment columns, from images
}


def register(top, groups) -> None:
    p = top.add_parser(
        "bench",
        help="run every registered estimator on built-in synthetic data and print the tables",
        description="Run every registered estimator on built-in synthetic data (G1, G2, G3 for "
        "the flexible arm; the marker experiments for the serial arm) and print paper-style tables.",
    )
    p.add_argument(
        "--only",
        default=None,
        help=f"comma-separated sections (default: all: {','.join(BENCH_SECTIONS)}); with --report, parts of "
        "the page (default: all: frame,flex,observability,scenes,table4,track,markers,cnn,calib)",
    )
    p.add_argument("--n", type=int, default=None, help="frames per group (default: each section's own)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic data")
    p.add_argument("--quick", action="store_true", help="a small, fast run")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument(
        "--scenes",
        type=int,
        default=None,
        metavar="K",
        help="flex: run every method on K random scenes (G3, clean masks) instead of the default scene; "
        "per-scene and pooled tables, with the share of frames whose mask determines each parameter",
    )
    p.add_argument(
        "--scene-seed",
        type=int,
        default=SCENE_SEED,
        help=f"with --scenes: the first scene's seed, scenes B, B+1, ... (default {SCENE_SEED}; "
        "report on seeds not used for tuning)",
    )
    p.add_argument(
        "--no-sequences",
        action="store_true",
        help="with --scenes: leave out the temporal methods (track) and their 30 fps sequences",
    )
    p.add_argument(
        "--weights",
        default=None,
        metavar="FILE",
        help="cnn: the CNN+MLP weights to compare (from 'poseflex train cnn'; default: the weights "
        "shipped with the package)",
    )
    p.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="write DIR/index.html instead: tables and figures (error CDFs, errors against observability, "
        "random scenes, a tracked sequence, the serial arm, a calibration); plain HTML and PNG",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from ..report import PARTS
    from . import UsageError

    known = PARTS if args.report is not None else tuple(BENCH_SECTIONS)
    names = [s.strip() for s in args.only.split(",") if s.strip()] if args.only is not None else list(known)
    unknown = [s for s in names if s not in known]
    if unknown:
        what = "report part" if args.report is not None else "bench section"
        raise UsageError(f"unknown {what}(s) {', '.join(unknown)} (known: {', '.join(known)})")
    if args.n is not None and args.n < 1:
        raise UsageError(f"--n must be >= 1, got {args.n}")
    if args.scenes is not None and args.scenes < 1:
        raise UsageError(f"--scenes must be >= 1, got {args.scenes}")
    if args.weights is not None:
        from pathlib import Path

        if not Path(args.weights).is_file():
            raise UsageError(f"--weights {args.weights}: no such file")
        if "cnn" not in names:
            raise UsageError("--weights is used by the cnn section, which --only leaves out")
    if args.report is not None:
        from ..report import write_report

        scenes = args.scenes if args.scenes is not None else (1 if args.quick else 3)
        page = write_report(args.report, n=args.n, seed=args.seed, quick=args.quick, scenes=scenes,
                            progress=not args.no_progress, weights=args.weights, parts=names)
        print(f"wrote {page}", file=sys.stderr)
        return 0
    for name in names:
        target, kwargs = BENCH_SECTIONS[name], {}
        if name == "flex" and args.scenes is not None:
            target = SCENES_SECTION
            kwargs = {"scenes": args.scenes, "scene_seed": args.scene_seed, "sequences": not args.no_sequences}
        if name == "cnn" and args.weights is not None:
            kwargs = {"weights": args.weights}
        module, _, attr = target.partition(":")
        fn = getattr(importlib.import_module(module), attr)
        t0 = time.perf_counter()
        text = fn(n=args.n, seed=args.seed, quick=args.quick, progress=not args.no_progress, **kwargs)
        print(text)
        print(f"[{name}: {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    return 0
