"""Benchmark of the CNN+MLP baseline (needs torch). Not run by the tests.

Default: the ``poseflex bench`` section ``cnn``: the shipped CNN+MLP (or ``--weights FILE``)
beside the chain fit and the per-marker method on the same test frames, the paper's protocol
(j1, j2, j3) and random poses, with per-class precision, recall and F-score. ``--train``: train a
small model on rendered frames first (the section's old behaviour, ``--n-train``, ``--epochs``,
``--optimizer``). ``--step-study``: the serial-arm paper's Table 2, class widths of 20, 15, 10 and
5 degrees trained on the same images (training time, accuracy, joint MAE, end-effector error).

    PYTHONPATH=. python benchmarks/bench_cnn.py --n-test 40
    PYTHONPATH=. python benchmarks/bench_cnn.py --weights my.pt
    PYTHONPATH=. python benchmarks/bench_cnn.py --train --n-test 40 --optimizer adam
    PYTHONPATH=. python benchmarks/bench_cnn.py --step-study --n-train 400 --epochs 6 --optimizer adam
"""

from __future__ import annotations

import argparse
import time

from poseflex_classic.cnn.bench import cnn_section, step_study


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--step-study", action="store_true", help="the paper's Table 2 instead")
    p.add_argument("--steps", default="20,15,10,5", help="class widths, degrees (step study)")
    p.add_argument(
        "--n-train", type=int, default=None, help="training frames (default: the section's size; 600 for the study)"
    )
    p.add_argument(
        "--n-test", type=int, default=None, help="test frames (per experiment; default 40, 60 for the study)"
    )
    p.add_argument("--weights", default=None, help="checkpoint to compare (default: the shipped weights)")
    p.add_argument("--train", action="store_true", help="train a small model here instead of loading weights")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    p.add_argument(
        "--epochs", type=int, default=None, help="CNN epochs per joint (default: the section's; 8 for the study)"
    )
    p.add_argument("--optimizer", default="sgd", choices=("sgd", "adam"), help="CNN optimiser (sgd: the paper's)")
    p.add_argument("--mlp-epochs", type=int, default=800, help="MLP epochs per joint (step study)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a tiny run (section only)")
    args = p.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    if args.step_study:
        steps = tuple(float(s) for s in args.steps.split(","))
        print(
            step_study(
                steps=steps,
                n_train=args.n_train or 600,
                n_test=args.n_test or 60,
                epochs=args.epochs or 8,
                mlp_epochs=args.mlp_epochs,
                seed=args.seed,
                progress=True,
                optimizer=args.optimizer,
            )
        )
    else:
        print(
            cnn_section(
                n=args.n_test,
                seed=args.seed,
                quick=args.quick,
                progress=True,
                optimizer=args.optimizer,
                n_train=args.n_train,
                epochs=args.epochs,
                weights=args.weights,
                train=args.train,
            )
        )
    print(f"[{time.perf_counter() - t0:.0f} s]")


if __name__ == "__main__":
    main()
