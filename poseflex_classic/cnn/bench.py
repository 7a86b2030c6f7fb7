"""``poseflex bench`` section ``cnn``: the CNN+MLP baseline beside the marker methods, and the
step-size study of the serial-arm paper's Table 2.

The section trains a small model on rendered frames of the paper's set-up (10 mm markers at
70 cm), half with the markers hidden, then runs ``chain``, ``per-marker`` and ``cnn`` on the same
test frames (random poses, markers visible, ``T_cam_base`` measured from the base markers for the
marker methods) and prints Tables 3-6 style results: per-class precision, recall and F-score of
each joint's classifier, and MSE, MAE, R^2 per joint with the end-effector error for all three.
Without torch it prints one line saying so.
"""

from __future__ import annotations

import time

import numpy as np

from ..markers.estimator import ChainEstimator, MarkerFrame, PerMarkerEstimator
from ..markers.metrics import format_table, joint_metrics
from ..markers.robot import default_robot
from .data import find_crop, preprocess, render_training_set

__all__ = ["cnn_section", "compare_methods", "step_study"]

#: (training frames, CNN epochs, MLP epochs, test frames) of the quick and the default runs.
QUICK = (60, 2, 40, 6)
DEFAULT = (1200, 15, 800, 40)


def _metrics(robot, q, results):
    qp = np.array([r.q if r.ok else np.full(robot.n_joints, np.nan) for r in results])
    ep = np.array([r.ee if r.ok else np.full(3, np.nan) for r in results])
    return joint_metrics(q, qp, robot.ee_position(q), ep)


def compare_methods(model, truth_robot, images, q, *, methods=("chain fit", "per-marker", "CNN+MLP")):
    """Run the marker methods and the CNN on the same frames; ``{label: joint_metrics}`` and the
    CNN's per-frame results."""
    from .estimator import CNNEstimator

    robot = truth_robot.replace(T_cam_base=None)
    frames = [MarkerFrame(f"{k:05d}", im) for k, im in enumerate(images)]
    rows, results = {}, {}
    for label in methods:
        est = {
            "chain fit": lambda: ChainEstimator(robot),
            "per-marker": lambda: PerMarkerEstimator(robot),
            "CNN+MLP": lambda: CNNEstimator(robot, weights=model),
        }[label]()
        t0 = time.perf_counter()
        res = list(est.estimate_sequence(frames))
        dt = (time.perf_counter() - t0) / max(len(frames), 1)
        rows[f"{label} [{1000 * dt:.0f} ms/f]"] = _metrics(robot, q, res)
        results[label] = res
    return rows, results


def cnn_section(*, n=None, seed=0, quick=False, progress=True, optimizer="sgd", n_train=None, epochs=None) -> str:
    """Train a small CNN+MLP and compare it with the marker methods; returns the text."""
    from ._torch import TorchMissingError, require_torch

    head = "== Serial arm: CNN+MLP baseline vs marker methods (paper Tables 3-6 style) =="
    try:
        require_torch()
    except TorchMissingError as exc:
        return f"{head}\n(skipped: {exc})"
    from .metrics import classification_report, format_classification
    from .train import TrainConfig, train_cnn

    n_train_d, epochs_d, mlp_epochs, n_test = QUICK if quick else DEFAULT
    n_test, n_train, epochs = n or n_test, n_train or n_train_d, epochs or epochs_d
    rng_train, rng_test = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    robot = default_robot(10.0, 700.0, known_base=True)
    t0 = time.perf_counter()
    images, q = render_training_set(robot, n_train, rng=rng_train, progress=progress)
    t_render = time.perf_counter() - t0
    config = TrainConfig(epochs=epochs, mlp_epochs=mlp_epochs, seed=seed, optimizer=optimizer)
    model, hist = train_cnn(images, q, robot, config, progress=progress)
    del images
    test_images, q_test = render_training_set(robot, n_test, rng=rng_test, markers_fraction=1.0, supersample=3)
    rows, results = compare_methods(model, robot, test_images, q_test)
    out = [
        head,
        f"training: {n_train} rendered frames (half without markers, {t_render:.0f} s to render), "
        f"crop {model.crop}, CNN on {model.config['images_cnn']} of them ({epochs} epochs, "
        f"{optimizer.upper()} lr {config.lr}), MLP on the other {model.config['images_mlp']} "
        f"({mlp_epochs} epochs), per joint, "
        f"{hist['seconds']:.0f} s wall / {hist['cpu_seconds']:.0f} s CPU "
        f"({config.threads} threads)",
        "",
        format_table(rows, title=f"-- 10 mm markers at 70 cm, {n_test} random test frames --"),
    ]
    cls = np.array([r.extras["cls"] for r in results["CNN+MLP"] if r.ok])
    for j, w in enumerate(model.windows):
        rep = classification_report(w.classify(q_test[:, j]), cls[:, j], w.n_classes)
        out += ["", format_classification(rep, w, title=f"-- classifier q_{j + 1} (test frames) --")]
    if quick:
        out.append("(quick: a tiny model; its figures say nothing about the method)")
    return "\n".join(out)


def step_study(
    *,
    steps=(20.0, 15.0, 10.0, 5.0),
    n_train: int = 600,
    n_test: int = 60,
    epochs: int = 8,
    mlp_epochs: int = 800,
    seed: int = 0,
    progress: bool = False,
    optimizer: str = "sgd",
) -> str:
    """The paper's Table 2: class width vs training time, error and images per class."""
    from .metrics import classification_report
    from .train import TrainConfig, train_cnn

    rng_train, rng_test = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    robot = default_robot(10.0, 700.0, known_base=True)
    images, q = render_training_set(robot, n_train, rng=rng_train, progress=progress)
    crop = find_crop(images)
    X = np.stack([preprocess(im, crop) for im in images])
    del images
    test, q_test = render_training_set(robot, n_test, rng=rng_test, markers_fraction=1.0)
    lines = [
        f"-- step-size study: {n_train} training frames (a fifth held out for the MLP), {n_test} test frames, "
        f"{epochs} CNN epochs ({optimizer.upper()}) --",
        f"{'step deg':>8}{'classes':>8}{'img/class':>10}{'train s':>9}{'CPU s':>8}"
        f"{'acc %':>7}{'MAE q_1':>9}{'MAE q_2':>9}{'MAE q_3':>9}{'EE mm':>8}",
    ]
    for step in steps:
        cfg = TrainConfig(step_deg=step, epochs=epochs, mlp_epochs=mlp_epochs, seed=seed, optimizer=optimizer)
        model, hist = train_cnn(None, q, robot, cfg, X=X, crop=crop, progress=progress)
        pred = model.predict(test)
        acc = np.mean(
            [
                classification_report(w.classify(q_test[:, j]), pred["cls"][:, j], w.n_classes)["accuracy"]
                for j, w in enumerate(model.windows)
            ]
        )
        qp = np.clip(pred["q"], robot.q_min, robot.q_max)
        m = joint_metrics(q_test, qp, robot.ee_position(q_test), robot.ee_position(qp))
        # images per populated class, averaged over the joints
        per_class = np.mean([n_train / len(np.unique(w.classify(q[:, j]))) for j, w in enumerate(model.windows)])
        maes = "".join(f"{jm['mae_deg']:9.2f}" for jm in m["joints"])
        lines.append(
            f"{step:8.0f}{model.windows[0].n_classes:8d}{per_class:10.0f}{hist['seconds']:9.0f}"
            f"{hist['cpu_seconds']:8.0f}{100 * acc:7.1f}{maes}{m['ee_mean_mm']:8.2f}"
        )
    return "\n".join(lines)
