"""``poseflex train cnn``: the serial-arm paper's CNN+MLP baseline (needs the ``torch`` extra)."""

from __future__ import annotations

import math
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
    p.add_argument("--epochs", type=int, default=100, help="CNN epochs per joint (default 100, the paper's)")
    p.add_argument("--mlp-epochs", type=int, default=100, help="MLP epochs per joint (default 100, the paper's)")
    p.add_argument("--step-deg", type=float, default=15.0, help="class width, degrees (default 15: 12 classes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and shuffling")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument(
        "--augment",
        action="store_true",
        help="perturb the CNN's training batches as a lab's camera would (brightness, contrast, "
        "noise, blur, shifts of up to 4 px of the 128 px input; ranges in poseflex_classic.cnn.train.AUGMENT)",
    )
    p.add_argument("--log", default=None, help="append one line per epoch (network, epoch, loss) to this file")
    p.add_argument(
        "--optimizer", choices=("sgd", "adam"), default="sgd", help="CNN optimiser (default sgd, the paper's)"
    )
    p.add_argument(
        "--mlp-holdout",
        type=float,
        default=0.2,
        help="share of the frames kept from the CNN to train the MLP on (default 0.2)",
    )
    p.add_argument(
        "--refit-mlp",
        default=None,
        metavar="WEIGHTS",
        help="keep the CNNs (and crop) of this checkpoint and train only the MLPs (give the same "
        "--data and --seed it was trained with, so the MLPs learn on the same held-out frames)",
    )
    p.add_argument(
        "--storage",
        choices=("float32", "float16", "int8"),
        default="float32",
        help="how the CNN weights are kept in the file (default float32; int8: a quarter of the size, "
        "each weight row scaled to 127)",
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

    pretrained = None
    if args.refit_mlp is not None:
        from ..cnn.train import CNNModel

        try:
            pretrained = CNNModel.load(args.refit_mlp)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if not math.isclose(pretrained.windows[0].step, math.radians(args.step_deg)):
            raise UsageError(f"--step-deg {args.step_deg} differs from the classes of {args.refit_mlp}")
    images, q, robot = load_datasets(args.data)
    config = TrainConfig(
        step_deg=args.step_deg,
        epochs=args.epochs,
        mlp_epochs=args.mlp_epochs,
        seed=args.seed,
        threads=args.threads,
        optimizer=args.optimizer,
        mlp_holdout=args.mlp_holdout,
        augment=args.augment,
    )
    source = {"data": [str(d) for d in args.data], **_provenance(args)}
    log = open(args.log, "a") if args.log else None  # closed below
    try:
        if log is not None:
            print(f"{len(images)} images from {', '.join(args.data)}; {config}", file=log, flush=True)
        model, hist = train_cnn(
            images, q, robot, config, source=source, progress=not args.no_progress, log=log, pretrained=pretrained
        )
    finally:
        if log is not None:
            log.close()
    model.save(args.out, storage=args.storage)
    what = (
        "MLPs refitted"
        if pretrained is not None
        else "final CNN loss " + ", ".join(f"{loss:.3f}" for loss in model.config["final_cnn_loss"])
    )
    print(
        f"wrote {args.out} ({len(images)} images, {robot.n_joints} joints, {hist['seconds']:.0f} s, {what})",
        file=sys.stderr,
    )
    return 0
