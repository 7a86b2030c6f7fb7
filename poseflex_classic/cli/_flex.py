"""``poseflex simulate|estimate|evaluate flex``: the flexible arm (SPEC section 6)."""

from __future__ import annotations

import sys


def register(top, groups) -> None:
    p = groups["simulate"].add_parser(
        "flex",
        help="render a flexible-arm dataset with ground truth",
        description="Render a SPEC flexible-arm dataset (scene.yaml, camera.yaml, masks/, images/, "
        "depth/, poses.csv). Groups: G1 only roll moves; G2 yaw and roll; G3 all four.",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--group", default="G3", choices=["G1", "G2", "G3"], help="pose group (default G3)")
    p.add_argument("--n", type=int, default=20, help="number of frames (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    p.add_argument("--scene", default=None, help="scene.yaml to render (default: the built-in endoscope)")
    p.add_argument(
        "--random-scene",
        type=int,
        default=None,
        metavar="S",
        help="render a random scene of seed S instead (arm, camera, lens, placement; written to scene.yaml)",
    )
    p.add_argument(
        "--corrupt",
        default=None,
        metavar="KIND[:S],...",
        help="corruptions with strength S in [0, 1]: bright, dark, occlusion, blur, mask-noise",
    )
    p.add_argument(
        "--variant",
        default=None,
        choices=["thick", "thin", "long", "short", "three-segment"],
        help="arm variant of the paper's Table 4",
    )
    p.add_argument(
        "--sequence",
        type=int,
        default=None,
        metavar="T",
        help="a smooth T-frame sequence (30 fps) with occlusion events instead of independent poses",
    )
    p.add_argument("--fps", type=float, default=30.0, help="sequence frame rate (default 30)")
    p.add_argument("--lost", type=float, default=0.10, help="sequence: fraction of whole frames lost (default 0.1)")
    p.add_argument(
        "--partial", type=float, default=0.20, help="sequence: fraction of partly occluded frames (default 0.2)"
    )
    p.add_argument("--blur", type=float, default=0.10, help="sequence: fraction of motion-blurred frames (default 0.1)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=simulate_flex)

    p = groups["estimate"].add_parser(
        "flex",
        help="estimate flexible-arm poses from a dataset",
        description="Run a registered estimator on every frame of a dataset (sorted by frame) and "
        "write the SPEC pose CSV. A frame that fails keeps its row with its status.",
    )
    p.add_argument(
        "dataset",
        nargs="+",
        metavar="INPUT",
        help="dataset folder (scene.yaml, masks/ or images/) or a video file; several with --out-dir",
    )
    p.add_argument("--method", default="skeleton", help="estimator name: skeleton, fit, track, ...")
    p.add_argument("--scene", default=None, help="scene.yaml (required for a video; overrides the folder's)")
    p.add_argument(
        "--smooth",
        action="store_true",
        help="track only: Rauch-Tung-Striebel smoothing over the whole sequence (offline)",
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an estimator option (repeatable; VALUE read as YAML: 3, 0.5, true, [1, 2]); "
        "an option the method does not have is an error",
    )
    p.add_argument("--out", default=None, help="output CSV of one input (default: standard output)")
    add_batch_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=estimate_flex)

    p = groups["evaluate"].add_parser(
        "flex",
        help="score a pose CSV against ground truth",
        description="Per-parameter mean, median, Acc5 and Acc10 (degrees) after canonical form, as in "
        "the flexible-arm paper's Tables 1-3; failed frames counted.",
    )
    p.add_argument("--truth", required=True, help="ground-truth pose CSV")
    p.add_argument("--pred", required=True, help="estimated pose CSV")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=evaluate_flex)


def simulate_flex(args) -> int:
    from ..flex.model.scene import default_scene, read_scene
    from ..flex.sim.corrupt import parse_corruptions, vary_arm
    from ..flex.sim.simulate import write_dataset
    from . import UsageError

    if args.n < 1:
        raise UsageError(f"--n must be >= 1, got {args.n}")
    if args.sequence is not None and args.sequence < 1:
        raise UsageError(f"--sequence must be >= 1, got {args.sequence}")
    parse_corruptions(args.corrupt)
    if args.random_scene is not None:
        from ..flex.sim.random_scene import random_scene

        if args.scene:
            raise UsageError("--scene and --random-scene exclude each other")
        if args.random_scene < 0:
            raise UsageError(f"--random-scene must be >= 0, got {args.random_scene}")
        scene = random_scene(args.random_scene, name=f"random-scene-{args.random_scene}")
    else:
        scene = read_scene(args.scene) if args.scene else default_scene()
    if args.variant:
        scene = scene.replace(arm=vary_arm(scene.arm, args.variant))
    if args.sequence is not None:
        from ..flex.sim.sequence import write_sequence

        out = write_sequence(
            args.out,
            scene,
            T=args.sequence,
            seed=args.seed,
            fps=args.fps,
            lost=args.lost,
            partial=args.partial,
            blur=args.blur,
            corrupt=args.corrupt,
            progress=not args.no_progress,
        )
        print(f"wrote a {args.sequence}-frame sequence to {out}", file=sys.stderr)
        return 0
    out = write_dataset(
        args.out,
        scene,
        group=args.group,
        n=args.n,
        seed=args.seed,
        corrupt=args.corrupt,
        progress=not args.no_progress,
    )
    print(f"wrote {args.n} frames to {out}", file=sys.stderr)
    return 0


def add_batch_arguments(p) -> None:
    """``--out-dir``, ``--workers``, ``--scheduler``: many inputs, here or on a Dask cluster."""
    p.add_argument(
        "--out-dir", default=None, metavar="DIR", help="write DIR/<input name>.csv (and .meta.json) per input"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=None, metavar="N", help="with --out-dir: a local Dask cluster of N processes"
    )
    where.add_argument(
        "--scheduler", default=None, metavar="ADDRESS", help="with --out-dir: a running dask scheduler (tcp://HOST:PORT)"
    )


def run_batch_command(args, kind: str, options: dict) -> int:
    """The ``--out-dir`` form of ``estimate flex|markers``: every input, exit 2 if any failed."""
    from ..batch import Job, run_batch
    from . import UsageError

    if args.out is not None:
        raise UsageError("--out and --out-dir exclude each other (--out is for one input)")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    scene = getattr(args, "scene", None)
    jobs = [Job(kind, str(path), args.method, dict(options), scene) for path in args.dataset]
    command = "poseflex " + " ".join(args.argv)
    client = cluster = None
    try:
        if args.workers is not None or args.scheduler is not None:
            try:
                from distributed import Client
            except ImportError:
                raise UsageError("--workers/--scheduler need Dask: pip install 'dask[distributed]'") from None
            if args.scheduler is not None:
                client = Client(args.scheduler, timeout="20s")
            else:
                from ..batch import local_cluster

                cluster = local_cluster(args.workers)  # quiet workers, the scheduler on a free port
                client = Client(cluster)
        report = run_batch(jobs, args.out_dir, client=client, progress=not args.no_progress, command=command)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    n = len(jobs)
    print(f"{n - len(report.failed)} of {n} inputs written to {args.out_dir} ({report.frames} frames)", file=sys.stderr)
    if report.failed:
        for path, reason in report.failed.items():
            print(f"poseflex: failed: {path}: {reason}", file=sys.stderr)
        print(f"poseflex: error: {len(report.failed)} of {n} inputs failed", file=sys.stderr)
        return 2
    return 0


def single_input(args) -> str:
    """The one input of a run without ``--out-dir`` (several, or a cluster, need it)."""
    from . import UsageError

    if len(args.dataset) > 1:
        raise UsageError(f"{len(args.dataset)} inputs need --out-dir DIR (one CSV per input)")
    if args.workers is not None or args.scheduler is not None:
        raise UsageError("--workers and --scheduler need --out-dir DIR")
    return args.dataset[0]


def parse_options(items) -> dict:
    """``KEY=VALUE`` strings as a dict, each value read as YAML (a number, a bool, a list)."""
    import yaml

    from . import UsageError

    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--option must be KEY=VALUE, got {item!r}")
        try:
            options[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise UsageError(f"--option {key.strip()}: cannot read the value {value!r}") from None
    return options


def estimate_flex(args) -> int:
    from ..estimators import get_flex
    from ..flex.eval.pipeline import estimate_dataset, write_meta
    from . import UsageError

    options = parse_options(args.option)
    if args.smooth:
        if "smooth" not in get_flex(args.method).option_names():
            raise UsageError(f"--smooth: method {args.method!r} cannot smooth (only a temporal method such as track)")
        options["smooth"] = True
    if args.out_dir is not None:
        return run_batch_command(args, "flex", options)
    text = estimate_dataset(
        single_input(args), args.method, out=args.out, progress=not args.no_progress, scene=args.scene, **options
    )
    if args.out is None:
        sys.stdout.write(text)
    else:
        info = {"command": "poseflex " + " ".join(args.argv), "method": args.method, **options}
        write_meta(args.out, info)
    return 0


def evaluate_flex(args) -> int:
    from pathlib import Path

    from ..flex.eval.pipeline import evaluate_files

    table, js = evaluate_files(args.truth, args.pred)
    print(table)
    if args.json:
        Path(args.json).write_text(js + "\n")
    return 0
