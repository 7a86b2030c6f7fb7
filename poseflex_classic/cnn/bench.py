"""``poseflex bench`` section ``cnn``: the CNN+MLP baseline beside the marker methods, and the
step-size study of the serial-arm paper's Table 2.

The section runs ``chain``, ``per-marker`` and ``cnn`` on the same rendered test frames of the
paper's set-up (10 mm markers at 70 cm; ``T_cam_base`` measured from the base markers for the
marker methods): the paper's protocol, experiments j1, j2, j3 (one joint swept over its range,
the others held), and random poses. It prints the paper's Tables 5-6 layout (MSE, MAE, R^2 per
joint in degrees, end-effector error mean and standard deviation in mm), first as the protocol
summary (each joint in the experiment that sweeps it, the paper's figures beside), then per
experiment; and Tables 3-4, per-class precision, recall and F-score of each joint's classifier
on the experiment that sweeps it.

By default the CNN+MLP is the one shipped with the package (``weights/``, see its README);
``weights=`` takes another checkpoint, ``train=True`` trains a small one first (the section's old
behaviour, ``benchmarks/bench_cnn.py --train``). Timing keeps one-time set-up (loading the
weights, building the detector, the first frame) apart from the per-frame cost on a warm
estimator, and names the machine and its threads. Without torch it prints one line saying so.
"""

from __future__ import annotations

import time

import numpy as np

from ..markers.bench import machine_summary
from ..markers.dataset import EXPERIMENTS
from ..markers.estimator import ChainEstimator, MarkerFrame, PerMarkerEstimator
from ..markers.metrics import PAPER_TABLES, format_table, joint_metrics
from ..markers.robot import default_robot
from .data import find_crop, preprocess, render_training_set

__all__ = ["cnn_section", "compare_methods", "step_study"]

#: (training frames, CNN epochs, MLP epochs, test frames) of the quick and the default runs with
#: ``train=True``.
QUICK = (60, 2, 40, 6)
DEFAULT = (1200, 15, 800, 40)
#: Test frames per experiment without ``train``: (quick, default).
TEST_FRAMES = (6, 40)
METHODS = ("chain fit", "per-marker", "CNN+MLP")


def _metrics(robot, q, results):
    qp = np.array([r.q if r.ok else np.full(robot.n_joints, np.nan) for r in results])
    ep = np.array([r.ee if r.ok else np.full(3, np.nan) for r in results])
    return joint_metrics(q, qp, robot.ee_position(q), ep)


def _build(label, robot, model):
    from .estimator import CNNEstimator

    return {
        "chain fit": lambda: ChainEstimator(robot),
        "per-marker": lambda: PerMarkerEstimator(robot),
        "CNN+MLP": lambda: CNNEstimator(robot, weights=model),
    }[label]()


def compare_methods(model, truth_robot, images, q, *, methods=METHODS):
    """Run the marker methods and the CNN on the same frames.

    Returns ``({label [ms/f]: joint_metrics}, {label: per-frame results})``; the ms/frame is the
    wall time of the whole run (set-up included) over the frames.
    """
    robot = truth_robot.replace(T_cam_base=None)
    frames = [MarkerFrame(f"{k:05d}", im) for k, im in enumerate(images)]
    rows, results = {}, {}
    for label in methods:
        t0 = time.perf_counter()
        res = list(_build(label, robot, model).estimate_sequence(frames))
        dt = (time.perf_counter() - t0) / max(len(frames), 1)
        rows[f"{label} [{1000 * dt:.0f} ms/f]"] = _metrics(robot, q, res)
        results[label] = res
    return rows, results


def _protocol_table(per_exp: dict, n: int) -> str:
    """The protocol summary: joint j in experiment j (MSE, MAE, R^2), EE per experiment."""
    exps = [e for e in EXPERIMENTS if e != "random"]
    head = f"{'method':<20} {'metric':<12}" + "".join(f"{f'q_{j + 1} ({e})':>11}" for j, e in enumerate(exps))
    lines = [
        f"-- the paper's protocol: joint j in experiment j (swept over its range, the others held), {n} frames each --",
        head,
        "-" * len(head),
    ]
    for label in per_exp[exps[0]]:
        ms = [per_exp[e][label][0] for e in exps]
        cells = (
            ("MSE deg2", [f"{m['joints'][j]['mse_deg2']:11.3f}" for j, m in enumerate(ms)]),
            ("MAE deg", [f"{m['joints'][j]['mae_deg']:11.3f}" for j, m in enumerate(ms)]),
            ("R2", [f"{m['joints'][j]['r2']:11.4f}" for j, m in enumerate(ms)]),
            ("EE mean mm", [f"{m['ee_mean_mm']:11.2f}" for m in ms]),
            ("EE std mm", [f"{m['ee_std_mm']:11.2f}" for m in ms]),
            ("failed", [f"{str(m['failed']) + '/' + str(m['frames']):>11}" for m in ms]),
        )
        for k, (name, vals) in enumerate(cells):
            lines.append(f"{label if k == 0 else '':<20} {name:<12}" + "".join(vals))
    for label, p in PAPER_TABLES.items():
        lines.append(
            f"{label:<20} {'MAE deg':<12}" + "".join(f"{v:11.2f}" for v in p["mae_deg"]) + f"   EE {p['ee_mean_mm']} mm"
        )
    return "\n".join(lines)


def _timed(est, frames, warm_frame):
    """Set-up (the first frame on a fresh estimator, s) and then the per-frame wall time (s)."""
    t0 = time.perf_counter()
    list(est.estimate_sequence([warm_frame]))
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = list(est.estimate_sequence(frames))
    return res, setup, (time.perf_counter() - t0) / max(len(frames), 1)


def cnn_section(
    *,
    n=None,
    seed=0,
    quick=False,
    progress=True,
    weights=None,
    train=False,
    optimizer="sgd",
    n_train=None,
    epochs=None,
) -> str:
    """The CNN+MLP beside the marker methods on the paper's protocol and random poses; the text.

    Parameters
    ----------
    n : int, optional
        Test frames per experiment (default 40, quick 6).
    seed : int
        Seed of the test frames (and of the training with ``train``).
    weights : path, optional
        A checkpoint of ``poseflex train cnn``; default the shipped one.
    train : bool
        Train a small model on rendered frames first (``n_train``, ``epochs``, ``optimizer``)
        instead of loading weights.
    """
    from ._torch import TorchMissingError, require_torch

    head = "== Serial arm: CNN+MLP baseline vs marker methods (paper Tables 3-6 layout) =="
    try:
        torch = require_torch()
    except TorchMissingError as exc:
        return f"{head}\n(skipped: {exc})"
    from .estimator import shipped_weights
    from .metrics import classification_report, format_classification
    from .train import CNNModel, TrainConfig, train_cnn

    rng_train, rng_test = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    robot = default_robot(10.0, 700.0, known_base=True)
    out = [head, machine_summary(torch_threads=torch.get_num_threads())]
    t0 = time.perf_counter()
    if train:
        n_train_d, epochs_d, mlp_epochs, n_test_d = QUICK if quick else DEFAULT
        n_train, epochs = n_train or n_train_d, epochs or epochs_d
        images, q = render_training_set(robot, n_train, rng=rng_train, progress=progress)
        t_render = time.perf_counter() - t0
        config = TrainConfig(epochs=epochs, mlp_epochs=mlp_epochs, seed=seed, optimizer=optimizer)
        model, hist = train_cnn(images, q, robot, config, progress=progress)
        del images
        out.append(
            f"model: trained here on {n_train} rendered frames (half without markers, {t_render:.0f} s to "
            f"render), crop {model.crop}, CNN on {model.config['images_cnn']} of them ({epochs} epochs, "
            f"{optimizer.upper()} lr {config.lr}), MLP on the other {model.config['images_mlp']} "
            f"({mlp_epochs} epochs), per joint, {hist['seconds']:.0f} s wall / {hist['cpu_seconds']:.0f} s CPU "
            f"({config.threads} threads)"
        )
    else:
        path = shipped_weights() if weights is None else weights
        try:
            model = CNNModel.load(path)
        except ValueError as exc:
            return "\n".join([*out, f"(skipped: {exc})"])
        n_test_d = TEST_FRAMES[1]
        c, tr = model.config, model.config["train"]
        cnn_from = c.get("cnn_from") or c
        out.append(
            f"model: {'the shipped weights' if weights is None else path} ({c['images']} rendered frames, CNN "
            f"{cnn_from['train']['epochs']} epochs {cnn_from['train']['optimizer'].upper()} lr {cnn_from['train']['lr']} "
            f"batch {cnn_from['train']['batch']}{', augmented' if cnn_from['train'].get('augment') else ''}; "
            f"MLP {tr['mlp_epochs']} epochs lr {tr['mlp_lr']} batch {tr['mlp_batch']}; loaded in "
            f"{time.perf_counter() - t0:.2f} s)"
        )
    n = n or (TEST_FRAMES[0] if quick else n_test_d)

    # the test frames, markers visible, rendered as the marker section and simulate markers do
    from ..markers.render import MarkerRenderer

    renderer = MarkerRenderer(robot)
    t0 = time.perf_counter()
    data = {}
    for exp in EXPERIMENTS:
        from ..markers.dataset import trajectory

        q = np.clip(trajectory(exp, n, rng=rng_test), robot.q_min, robot.q_max)
        data[exp] = (q, [MarkerFrame(f"{k:05d}", renderer.render(q[k], rng=rng_test)) for k in range(n)])
    t_render = time.perf_counter() - t0

    free = robot.replace(T_cam_base=None)
    per_exp, setup, per_frame = {e: {} for e in EXPERIMENTS}, {}, {label: [] for label in METHODS}
    warm = data["random"][1][0]
    for label in METHODS:
        t0 = time.perf_counter()
        est = _build(label, free, model)
        built = time.perf_counter() - t0
        for k, exp in enumerate(EXPERIMENTS):
            q, frames = data[exp]
            res, first, dt = _timed(est, frames, warm)
            if k == 0:
                setup[label] = (built, first)
            per_frame[label].append(dt)
            per_exp[exp][label] = (_metrics(free, q, res), res)

    out += ["", _protocol_table(per_exp, n)]
    for exp in EXPERIMENTS:
        what = "random poses" if exp == "random" else f"experiment {exp}"
        rows = {label: m for label, (m, _) in per_exp[exp].items()}
        out += ["", format_table(rows, title=f"-- 10 mm markers at 70 cm, {what}, {n} frames --", paper=False)]
    for j, w in enumerate(model.windows):
        exp = EXPERIMENTS[j] if j < len(EXPERIMENTS) - 1 else "random"
        q = data[exp][0]
        cls = np.array([r.extras["cls"] for r in per_exp[exp]["CNN+MLP"][1]])
        rep = classification_report(w.classify(q[:, j]), cls[:, j], w.n_classes)
        out += ["", format_classification(rep, w, title=f"-- classifier q_{j + 1}, experiment {exp} --")]

    out += ["", f"-- time: {4 * n} test frames rendered in {t_render:.1f} s --"]
    out.append(f"{'method':<12}{'build s':>9}{'first frame s':>15}{'then ms/frame':>15}   (per experiment)")
    for label in METHODS:
        b, f = setup[label]
        each = ", ".join(f"{1000 * t:.1f}" for t in per_frame[label])
        out.append(f"{label:<12}{b:9.2f}{f:15.2f}{1000 * np.median(per_frame[label]):15.1f}   ({each})")
    out.append(
        "build: the estimator (CNN: the networks from the weights; marker methods: the detector); first frame: "
        "one frame on the fresh estimator; then: wall time over the frames of each experiment, warm, "
        "batched for the CNN, the base pose measured once per sequence for the marker methods"
    )
    if quick:
        out.append(f"(quick: {n} frames per experiment; the figures are noisy)")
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
