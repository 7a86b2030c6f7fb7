"""Training, saving and running the CNN+MLP baseline (the serial-arm paper's learned method).

Per joint, a :func:`~poseflex_classic.cnn.model.make_classifier` CNN is trained with
cross-entropy on the joint's class (SGD, lr 0.0008, batch 30, as the paper), then a
:func:`~poseflex_classic.cnn.model.make_regressor` MLP is trained with squared error from the
CNN's softmax probabilities to the normalised angle (SGD, lr 0.001, batch 16). The paper gives the
optimiser and its rates, not the momentum, the initial weights or the number of epochs: we use
momentum 0.9 (plain SGD at lr 0.0008 barely moves in the few epochs a CPU allows) and, for the CNN,
Glorot-uniform weights with zero biases (the Keras defaults), and say so in the configuration saved with the
weights. Further choices of ours (figures in ``docs/cnn_bench.txt``):

- every image is standardised to zero mean and unit spread (``input_norm="image"``): the arm is a
  low-contrast grey on grey. In a 3-epoch test on q_3 (700 frames, 200 validation frames) the
  validation accuracy was 13.5 % with the fixed scaling, 33 % standardised and 38.5 % standardised
  with Glorot weights;
- the MLP learns from the probabilities on a held-out ``mlp_holdout`` share of the frames (the CNN
  never trains on them): on its own training frames the CNN is over-confident, so an MLP fitted
  there learns little of the CNN's real mistakes (argued, not measured in isolation);
- ``optimizer="adam"`` (same lr) is offered as a deviation from the paper, reported separately
  (46.5 % in the same 3-epoch test).

A checkpoint (``torch.save``) holds ``format``, ``config`` (JSON: the class windows, the crop, the
camera size, every training setting, the data it saw, times and final losses) and the state dicts
of every joint's two networks; :meth:`CNNModel.load` reads it with ``weights_only=True``.
"""

from __future__ import annotations

import json
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ._torch import require_torch
from .data import ClassWindow, class_windows, find_crop, preprocess
from .model import INITS, make_classifier, make_regressor

__all__ = ["CHECKPOINT_FORMAT", "INPUT_NORMS", "OPTIMIZERS", "CNNModel", "TrainConfig", "train_cnn"]

CHECKPOINT_FORMAT = "poseflex-cnn-mlp/1"


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of :func:`train_cnn`; saved with the weights.

    ``epochs`` and ``mlp_epochs`` are passes over the training images; ``threads`` caps torch's
    CPU threads while training; ``seed`` fixes initial weights, shuffling and dropout.
    """

    step_deg: float = 15.0
    epochs: int = 15
    lr: float = 0.0008
    batch: int = 30
    mlp_epochs: int = 800
    mlp_lr: float = 0.001
    mlp_batch: int = 16
    momentum: float = 0.9
    dropout: float = 0.25
    seed: int = 0
    threads: int = 2
    optimizer: str = "sgd"
    init: str = "glorot"
    input_norm: str = "image"
    mlp_holdout: float = 0.2

    def __post_init__(self) -> None:
        for name in ("epochs", "batch", "mlp_epochs", "mlp_batch", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("step_deg", "lr", "mlp_lr"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        for name, allowed in (("optimizer", OPTIMIZERS), ("init", INITS), ("input_norm", INPUT_NORMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if not 0.0 <= self.mlp_holdout < 1.0:
            raise ValueError(f"mlp_holdout must be in [0, 1), got {self.mlp_holdout}")


#: CNN optimisers: ``"sgd"`` (the paper's; with ``momentum``) or ``"adam"`` (a deviation, offered
#: as an option).
OPTIMIZERS = ("sgd", "adam")
#: Input scaling: ``"image"`` standardises each image to zero mean and unit standard deviation
#: (the arm is a low-contrast grey on grey); ``"fixed"`` is ``(x - 127.5) / 64`` (the first version's, kept for its checkpoints).
INPUT_NORMS = ("image", "fixed")
INPUT_SHIFT, INPUT_SCALE = 127.5, 64.0


def _to_tensor(torch, X: np.ndarray, norm: str = "fixed"):
    """``(N, 128, 128, 3)`` uint8 to ``(N, 3, 128, 128)`` float32, scaled as ``norm`` says."""
    x = torch.from_numpy(np.ascontiguousarray(X)).permute(0, 3, 1, 2).float()
    if norm == "image":
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        std = x.std(dim=(1, 2, 3), keepdim=True).clamp_(min=1.0)
        return x.sub_(mean).div_(std)
    return x.sub_(INPUT_SHIFT).div_(INPUT_SCALE)


class CNNModel:
    """Trained per-joint classifiers and regressors with their class windows and crop.

    Build with :func:`train_cnn` or :meth:`load`; predict with :meth:`predict`.
    """

    def __init__(self, config: dict, classifiers: list, regressors: list) -> None:
        self.config = config
        self.windows = [ClassWindow(**w) for w in config["windows"]]
        self.crop = tuple(int(c) for c in config["crop"])
        self.input_norm = config["train"].get("input_norm", "fixed")
        self.classifiers = classifiers
        self.regressors = regressors
        for net in (*classifiers, *regressors):
            net.eval()

    @property
    def n_joints(self) -> int:
        return len(self.windows)

    def prepare(self, images) -> np.ndarray:
        """Full-size images to the network input ``(N, 128, 128, 3)`` uint8."""
        return np.stack([preprocess(im, self.crop) for im in images])

    def predict(self, images=None, *, X=None, batch: int = 64) -> dict:
        """Joint angles from full-size ``images`` (or prepared ``X``).

        Returns ``{'q': (N, n) radians, 'cls': (N, n) class indices, 'probs': list of (N, k_j)}``.
        """
        torch = require_torch()
        if X is None:
            X = self.prepare(images)
        probs = [[] for _ in range(self.n_joints)]
        y = [[] for _ in range(self.n_joints)]
        with torch.no_grad():
            for b in range(0, len(X), batch):
                xb = _to_tensor(torch, X[b : b + batch], self.input_norm)
                for j in range(self.n_joints):
                    p = torch.softmax(self.classifiers[j](xb), dim=1)
                    probs[j].append(p.numpy())
                    y[j].append(self.regressors[j](p).numpy())
        probs = [np.concatenate(p) for p in probs]
        q = np.stack([w.denormalise(np.concatenate(yj)) for w, yj in zip(self.windows, y, strict=True)], 1)
        cls = np.stack([p.argmax(1) for p in probs], 1)
        return {"q": q, "cls": cls, "probs": probs}

    def save(self, path) -> Path:
        """Write the checkpoint (weights and their training configuration)."""
        torch = require_torch()
        path = Path(path)
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "config": json.dumps(self.config),
                "classifiers": [net.state_dict() for net in self.classifiers],
                "regressors": [net.state_dict() for net in self.regressors],
            },
            path,
        )
        return path

    @classmethod
    def load(cls, path) -> CNNModel:
        """Read a checkpoint written by :meth:`save`."""
        torch = require_torch()
        path = Path(path)
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{path}: cannot read the CNN weights ({exc})") from exc
        if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
        config = json.loads(ck["config"])
        dropout = config["train"]["dropout"]
        clf, reg = [], []
        for w, sc, sr in zip(config["windows"], ck["classifiers"], ck["regressors"], strict=True):
            c = make_classifier(w["n_classes"], dropout=dropout, init="torch")
            c.load_state_dict(sc)
            r = make_regressor(w["n_classes"], init="torch")
            r.load_state_dict(sr)
            clf.append(c)
            reg.append(r)
        return cls(config, clf, reg)


def _fit(torch, net, X, target, loss_fn, *, lr, momentum, batch, epochs, gen, progress, desc, optimizer="sgd"):
    if optimizer == "adam":
        opt = torch.optim.Adam(net.parameters(), lr=lr)
    else:
        opt = torch.optim.SGD(net.parameters(), lr=lr, momentum=momentum)
    n = X.shape[0]
    losses = []
    it = range(epochs)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=desc, unit="epoch", leave=False)
    for _ in it:
        net.train()
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for b in range(0, n, batch):
            idx = perm[b : b + batch]
            opt.zero_grad()
            loss = loss_fn(net(X[idx]), target[idx])
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / n)
    net.eval()
    return losses


def train_cnn(
    images,
    q,
    robot,
    config: TrainConfig | None = None,
    *,
    X=None,
    crop=None,
    source: dict | None = None,
    progress: bool = False,
) -> tuple[CNNModel, dict]:
    """Train the CNN+MLP for every joint.

    Parameters
    ----------
    images : list of (H, W[, 3]) uint8 ndarray
        Full-size frames from the robot's camera (ignored where ``X`` is given, except for size).
    q : (N, n) array_like
        Their joint angles, radians.
    robot : Robot
        Its joint ranges fix the class windows; its camera the image size.
    config : TrainConfig, optional
    X : (N, 128, 128, 3) uint8 ndarray, optional
        Images already prepared with ``crop`` (saves the resizing when several models share data).
    crop : (u0, v0, side), optional
        Default: :func:`~poseflex_classic.cnn.data.find_crop` of the images.
    source : dict, optional
        What the data was (folders, seeds); saved in the configuration.

    Returns
    -------
    model : CNNModel
    history : dict
        ``cnn_loss`` and ``mlp_loss`` per joint and epoch, ``seconds`` (wall) and
        ``cpu_seconds`` (process time) of the training alone.
    """
    torch = require_torch()
    config = config or TrainConfig()
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape != (len(images) if X is None else len(X), robot.n_joints):
        raise ValueError(f"q must have shape (N, {robot.n_joints}) matching the images, got {q.shape}")
    if crop is None:
        crop = find_crop(images)
    if X is None:
        X = np.stack([preprocess(im, crop) for im in images])
    windows = class_windows(robot.q_min, robot.q_max, config.step_deg)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(min(config.threads, old_threads))
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        gen = torch.Generator().manual_seed(config.seed)
        Xt = _to_tensor(torch, X, config.input_norm)
        # the MLP learns from the CNN's probabilities on frames the CNN did not see: on its own
        # training frames the CNN is over-confident, and the MLP would learn nothing of its errors
        n_hold = round(config.mlp_holdout * len(Xt))
        order = np.random.default_rng(config.seed).permutation(len(Xt))
        i_cnn, i_mlp = (order[n_hold:], order[:n_hold]) if n_hold >= 1 else (order, order)
        X_cnn, X_mlp = Xt[torch.from_numpy(i_cnn)], Xt[torch.from_numpy(i_mlp)]
        clfs, regs, hist_c, hist_m = [], [], [], []
        ce = torch.nn.functional.cross_entropy
        mse = torch.nn.functional.mse_loss
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)  # dropout masks
            for j, w in enumerate(windows):
                y = torch.from_numpy(w.classify(q[i_cnn, j]))
                clf = make_classifier(w.n_classes, dropout=config.dropout, seed=config.seed + j, init=config.init)
                hist_c.append(
                    _fit(
                        torch,
                        clf,
                        X_cnn,
                        y,
                        ce,
                        lr=config.lr,
                        momentum=config.momentum,
                        batch=config.batch,
                        epochs=config.epochs,
                        gen=gen,
                        progress=progress,
                        desc=f"CNN q_{j + 1}",
                        optimizer=config.optimizer,
                    )
                )
                with torch.no_grad():
                    P = torch.cat([torch.softmax(clf(X_mlp[b : b + 64]), 1) for b in range(0, len(X_mlp), 64)])
                target = torch.from_numpy(w.normalise(q[i_mlp, j]).astype(np.float32))
                reg = make_regressor(w.n_classes, seed=config.seed + 100 + j)
                hist_m.append(
                    _fit(
                        torch,
                        reg,
                        P,
                        target,
                        mse,
                        lr=config.mlp_lr,
                        momentum=config.momentum,
                        batch=config.mlp_batch,
                        epochs=config.mlp_epochs,
                        gen=gen,
                        progress=progress,
                        desc=f"MLP q_{j + 1}",
                    )
                )
                clfs.append(clf)
                regs.append(reg)
    finally:
        torch.set_num_threads(old_threads)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    from .._version import __version__

    cfg = {
        "tool": f"poseflex-classic {__version__}",
        "torch": torch.__version__,
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "n_joints": robot.n_joints,
        "image_size": list(robot.camera.size),
        "crop": [int(c) for c in crop],
        "windows": [w.as_dict() for w in windows],
        "train": asdict(config),
        "images": len(X),
        "images_cnn": len(i_cnn),
        "images_mlp": len(i_mlp),
        "source": source or {},
        "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu, 2),
        "final_cnn_loss": [h[-1] for h in hist_c],
        "final_mlp_loss": [h[-1] for h in hist_m],
    }
    history = {"cnn_loss": hist_c, "mlp_loss": hist_m, "seconds": seconds, "cpu_seconds": cpu}
    return CNNModel(cfg, clfs, regs), history
