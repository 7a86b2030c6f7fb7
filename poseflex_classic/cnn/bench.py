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

__all__ = ["cnn_section", "compare_methods", "format_cnn_bench", "plot_protocol", "protocol_errors", "run_cnn_bench", "step_study"]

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


def _load_model(weights):
    """The checkpoint (default: the shipped one) and a line saying what it is."""
    from .estimator import shipped_weights
    from .train import CNNModel

    t0 = time.perf_counter()
    path = shipped_weights() if weights is None else weights
    model = CNNModel.load(path)
    c, tr = model.config, model.config["train"]
    cnn_from = c
    while cnn_from.get("cnn_from"):  # MLPs refitted (perhaps more than once): the CNNs' own training
        cnn_from = cnn_from["cnn_from"]
    ct = cnn_from["train"]
    n_cnn = cnn_from.get("images_cnn", cnn_from["images"])
    line = (
        f"model: {'the shipped weights' if weights is None else path} (CNN: {n_cnn} rendered frames, "
        f"{ct['epochs']} epochs {ct['optimizer'].upper()} lr {ct['lr']} batch {ct['batch']}"
        f"{', augmented' if ct.get('augment') else ''}; MLP: {c.get('images_mlp', c['images'])} frames, "
        f"{tr['mlp_epochs']} epochs lr {tr['mlp_lr']} batch {tr['mlp_batch']}; loaded in "
        f"{time.perf_counter() - t0:.2f} s)"
    )
    return model, line


def run_cnn_bench(*, n=None, seed=0, quick=False, progress=True, weights=None, model=None, methods=METHODS) -> dict:
    """Chain fit, per-marker and the CNN+MLP on the same test frames of each experiment.

    Parameters
    ----------
    n : int, optional
        Test frames per experiment (default 40, quick 6).
    seed : int
        Seed of the test frames.
    weights : path, optional
        A checkpoint of ``poseflex train cnn``; default the shipped one.
    model : CNNModel, optional
        A model in memory instead of ``weights``.
    methods : sequence of str
        Of :data:`METHODS`; without ``"CNN+MLP"`` no model is loaded (and torch is not needed).

    Returns
    -------
    dict
        ``robot`` (the estimators' robot, ``T_cam_base`` measured), ``model``, ``model_line`` (what
        was loaded), ``data`` ({experiment: (q (n, 3) rad, frames)}), ``results`` ({experiment:
        {method: (joint_metrics, per-frame results)}}), ``setup`` ({method: (build s, first
        frame s)}), ``ms`` ({method: [warm ms per frame, per experiment]}), ``render_s``.

    Examples
    --------
    >>> run = run_cnn_bench(n=2, progress=False)  # doctest: +SKIP
    >>> run["results"]["j1"]["CNN+MLP"][0]["joints"][0]["mae_deg"]  # doctest: +SKIP
    """
    rng_test = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    robot = default_robot(10.0, 700.0, known_base=True)
    model_line = "model: given in memory" if model is not None else "model: none (no CNN+MLP)"
    if model is None and "CNN+MLP" in methods:
        model, model_line = _load_model(weights)
    n = n or TEST_FRAMES[1 - bool(quick)]

    # the test frames, markers visible, rendered as the marker section and simulate markers do
    from ..markers.dataset import trajectory
    from ..markers.render import MarkerRenderer

    renderer = MarkerRenderer(robot)
    t0 = time.perf_counter()
    data = {}
    for exp in EXPERIMENTS:
        q = np.clip(trajectory(exp, n, rng=rng_test), robot.q_min, robot.q_max)
        data[exp] = (q, [MarkerFrame(f"{k:05d}", renderer.render(q[k], rng=rng_test)) for k in range(n)])
    render_s = time.perf_counter() - t0

    free = robot.replace(T_cam_base=None)
    per_exp, setup, per_frame = {e: {} for e in EXPERIMENTS}, {}, {label: [] for label in methods}
    warm = data["random"][1][0]
    for label in methods:
        t0 = time.perf_counter()
        est = _build(label, free, model)
        built = time.perf_counter() - t0
        for k, exp in enumerate(EXPERIMENTS):
            q, frames = data[exp]
            res, first, dt = _timed(est, frames, warm)
            if k == 0:
                setup[label] = (built, first)
            per_frame[label].append(1000.0 * dt)
            per_exp[exp][label] = (_metrics(free, q, res), res)
    return {
        "robot": free,
        "model": model,
        "model_line": model_line,
        "n": n,
        "data": data,
        "results": per_exp,
        "setup": setup,
        "ms": per_frame,
        "render_s": render_s,
    }


def format_cnn_bench(run: dict, *, quick: bool = False) -> str:
    """The tables of :func:`run_cnn_bench`: protocol summary, per experiment, classifiers, time."""
    from .metrics import classification_report, format_classification

    n, per_exp, model = run["n"], run["results"], run["model"]
    out = ["", _protocol_table(per_exp, n)]
    for exp in EXPERIMENTS:
        what = "random poses" if exp == "random" else f"experiment {exp}"
        rows = {label: m for label, (m, _) in per_exp[exp].items()}
        out += ["", format_table(rows, title=f"-- 10 mm markers at 70 cm, {what}, {n} frames --", paper=False)]
    for j, w in enumerate(model.windows if model is not None else []):
        exp = EXPERIMENTS[j] if j < len(EXPERIMENTS) - 1 else "random"
        q = run["data"][exp][0]
        cls = np.array([r.extras["cls"] for r in per_exp[exp]["CNN+MLP"][1]])
        rep = classification_report(w.classify(q[:, j]), cls[:, j], w.n_classes)
        out += ["", format_classification(rep, w, title=f"-- classifier q_{j + 1}, experiment {exp} --")]

    out += ["", f"-- time: {4 * n} test frames rendered in {run['render_s']:.1f} s --"]
    out.append(f"{'method':<12}{'build s':>9}{'first frame s':>15}{'then ms/frame':>15}   (per experiment)")
    for label in run["setup"]:
        b, f = run["setup"][label]
        each = ", ".join(f"{t:.1f}" for t in run["ms"][label])
        out.append(f"{label:<12}{b:9.2f}{f:15.2f}{np.median(run['ms'][label]):15.1f}   ({each})")
    out.append(
        "build: the estimator (CNN: the networks from the weights; marker methods: the detector); first frame: "
        "one frame on the fresh estimator; then: wall time over the frames of each experiment, warm, "
        "batched for the CNN, the base pose measured once per sequence for the marker methods"
    )
    if quick:
        out.append(f"(quick: {n} frames per experiment; the figures are noisy)")
    return "\n".join(out)


def protocol_errors(run: dict) -> dict:
    """Absolute errors in degrees of joint j in experiment j (the paper's protocol), and of every
    joint on random poses: ``{method: {"q_1 (j1)": (n,), ..., "random q_1": (n,), ...}}``, NaN
    for a failed frame."""
    out: dict = {}
    for label in run["setup"]:
        d = out.setdefault(label, {})
        for exp in EXPERIMENTS:
            q, _ = run["data"][exp]
            res = run["results"][exp][label][1]
            qp = np.array([r.q if r.ok else np.full(q.shape[1], np.nan) for r in res])
            e = np.rad2deg(np.abs(qp - q))
            if exp == "random":
                d.update({f"random q_{j + 1}": e[:, j] for j in range(q.shape[1])})
            else:
                j = EXPERIMENTS.index(exp)
                d[f"q_{j + 1} ({exp})"] = e[:, j]
    return out


def plot_protocol(run: dict, path=None, *, axes=None):
    """Per-joint MAE bars (the paper's protocol and random poses, the paper's CNN+MLP and
    ArUco-PnP beside) and the error CDF of each method on the protocol; saves to ``path``."""
    if axes is None and path is not None:
        import matplotlib

        matplotlib.use("Agg")  # a file, no display
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    errs = protocol_errors(run)
    fig = None
    if axes is None:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    keys = list(next(iter(errs.values())))
    rows = {m: [float(np.nanmean(e[k])) for k in keys] for m, e in errs.items()}
    for label, p in PAPER_TABLES.items():
        rows[f"{label}"] = list(p["mae_deg"]) + [np.nan] * (len(keys) - len(p["mae_deg"]))
    width = 0.8 / len(rows)
    x = np.arange(len(keys))
    for k, (m, v) in enumerate(rows.items()):
        axes[0].bar(x + k * width, v, width, label=m, hatch="//" if "paper" in m else None, alpha=0.6 if "paper" in m else 1)
    axes[0].set_xticks(x + width * (len(rows) - 1) / 2, keys, fontsize=8, rotation=20)
    axes[0].set_yscale("log")
    axes[0].yaxis.set_major_formatter(FormatStrFormatter("%g"))
    axes[0].yaxis.set_minor_formatter(NullFormatter())
    axes[0].set(ylabel="MAE, deg (log)", title=f"serial arm: joint errors, {run['n']} frames per experiment")
    top = np.nanmax([v for vals in rows.values() for v in vals] + [1.0])
    axes[0].set_ylim(top=top * 40)  # room above the bars for the legend (a log axis)
    axes[0].legend(fontsize=7, ncol=3, loc="upper left")
    for m, e in errs.items():
        v = np.concatenate([e[k] for k in keys if not k.startswith("random")])
        v = np.sort(np.nan_to_num(v, nan=np.inf))
        axes[1].step(v, np.arange(1, v.size + 1) / v.size, where="post", label=m)
    axes[1].set_xscale("log")
    axes[1].set(xlabel="|error|, deg (log)", ylabel="share of frames", title="the paper's protocol: error CDF",
                ylim=(0, 1.02))
    axes[1].legend(fontsize=7)
    if fig is not None:
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=90)
            plt.close(fig)
    return axes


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
    keep=None,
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
    keep : dict, optional
        Receives the run (:func:`run_cnn_bench`'s dict), for figures.
    """
    from ._torch import TorchMissingError, require_torch

    head = "== Serial arm: CNN+MLP baseline vs marker methods (paper Tables 3-6 layout) =="
    try:
        torch = require_torch()
    except TorchMissingError as exc:
        return f"{head}\n(skipped: {exc})"
    from .train import TrainConfig, train_cnn

    out = [head, machine_summary(torch_threads=torch.get_num_threads())]
    model = model_line = None
    if train:
        rng_train = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[0])
        robot = default_robot(10.0, 700.0, known_base=True)
        n_train_d, epochs_d, mlp_epochs, n_test_d = QUICK if quick else DEFAULT
        n_train, epochs = n_train or n_train_d, epochs or epochs_d
        t0 = time.perf_counter()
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
        n = n or (TEST_FRAMES[0] if quick else n_test_d)
    else:
        try:
            model, model_line = _load_model(weights)
        except ValueError as exc:  # unreadable weights
            return "\n".join([*out, f"(skipped: {exc})"])
        out.append(model_line)
    run = run_cnn_bench(n=n, seed=seed, quick=quick, progress=progress, model=model)
    if keep is not None:
        keep.update(run)
    return "\n".join(out) + format_cnn_bench(run, quick=quick)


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
