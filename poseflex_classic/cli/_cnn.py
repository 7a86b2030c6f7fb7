"""``poseflex train cnn``: the serial-arm paper's CNN+MLP baseline (needs the ``torch`` extra)."""

from __future__ import annotations

import sys


def register(top, groups) -> None:
    p = groups["train"].add_parser(
        "cnn",
        help="train the CNN+MLP joint-angle baseline on simulate-markers datasets (needs torch)",
        description="Train, per joint, the serial-arm paper's CNN (12 classes of 15 degrees on a "
        "128x128 crop of the frame) and the MLP that regresses the angle from the class "
        "probabilities; saves the weights with their training configuration. Needs torch: "
        "pip install 'poseflex-classic[torch]'.",
    )
    p.add_argument("--data", required=True, nargs="+", help="dataset folder(s) with robot.yaml, images/, joints.csv")
    p.add_argument("--out", required=True, help="checkpoint file to write (e.g. weights.pt)")
    p.add_argument("--epochs", type=int, default=15, help="CNN epochs per joint (default 15)")
    p.add_argument("--mlp-epochs", type=int, default=800, help="MLP epochs per joint (default 800)")
    p.add_argument("--step-deg", type=float, default=15.0, help="class width, degrees (default 15: 12 classes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and shuffling")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument(
        "--optimizer", choices=("sgd", "adam"), default="sgd", help="CNN optimiser (default sgd, the paper's)"
    )
    p.add_argument(
        "--mlp-holdout",
        type=float,
        default=0.2,
        help="share of the frames kept from the CNN to train the MLP on (default 0.2)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run_train)


def run_train(args) -> int:
    from . import UsageError

    if args.epochs < 1 or args.mlp_epochs < 1:
        raise UsageError("--epochs and --mlp-epochs must be >= 1")
    if not args.step_deg > 0:
        raise UsageError(f"--step-deg must be > 0, got {args.step_deg}")
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    if not 0.0 <= args.mlp_holdout < 1.0:
        raise UsageError(f"--mlp-holdout must be in [0, 1), got {args.mlp_holdout}")
    from ..cnn._torch import TorchMissingError, require_torch

    try:
        require_torch("poseflex train cnn")
    except TorchMissingError as exc:
        raise UsageError(str(exc)) from None
    from ..cnn.data import load_datasets
    from ..cnn.train import TrainConfig, train_cnn
    from ._markers import _provenance

    images, q, robot = load_datasets(args.data)
    config = TrainConfig(
        step_deg=args.step_deg,
        epochs=args.epochs,
        mlp_epochs=args.mlp_epochs,
        seed=args.seed,
        threads=args.threads,
        optimizer=args.optimizer,
        mlp_holdout=args.mlp_holdout,
    )
    source = {"data": [str(d) for d in args.data], **_provenance(args)}
    model, hist = train_cnn(images, q, robot, config, source=source, progress=not args.no_progress)
    model.save(args.out)
    print(
        f"wrote {args.out} ({len(images)} images, {robot.n_joints} joints, "
        f"{hist['seconds']:.0f} s, final CNN loss " + ", ".join(f"{h[-1]:.3f}" for h in hist["cnn_loss"]) + ")",
        file=sys.stderr,
    )
    return 0
