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
  (46.5 % in the same 3-epoch test);
- ``augment=True`` perturbs every CNN training batch the way a lab's camera differs from our
  renders (:func:`augment_batch`, ranges in :data:`AUGMENT`): brightness, contrast, sensor noise,
  blur and small shifts of the crop. It is off by default (the step study and the tests train
  without it); the shipped weights (``poseflex_classic/cnn/data/weights.pt``) were trained with it.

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

__all__ = [
    "AUGMENT",
    "CHECKPOINT_FORMAT",
    "INPUT_NORMS",
    "OPTIMIZERS",
    "READABLE_FORMATS",
    "STORAGES",
    "CNNModel",
    "TrainConfig",
    "augment_batch",
    "train_cnn",
]

CHECKPOINT_FORMAT = "poseflex-cnn-mlp/2"
#: Formats :meth:`CNNModel.load` reads: ``/1`` (float32 only) and ``/2`` (with ``storage``).
READABLE_FORMATS = ("poseflex-cnn-mlp/1", CHECKPOINT_FORMAT)
#: How :meth:`CNNModel.save` keeps the CNN's weight matrices.
STORAGES = ("float32", "float16", "int8")


def _pack(torch, state: dict, storage: str) -> dict:
    """A state dict with its weights (2-D or more) as ``storage``; int8 adds ``<key>.scale``."""
    out = {}
    for key, t in state.items():
        if t.ndim < 2 or storage == "float32":
            out[key] = t
        elif storage == "float16":
            out[key] = t.half()
        else:
            scale = t.abs().flatten(1).amax(1).clamp(min=1e-12) / 127.0
            shape = (-1,) + (1,) * (t.ndim - 1)
            out[key] = torch.round(t / scale.view(shape)).clamp(-127, 127).to(torch.int8)
            out[key + ".scale"] = scale.float()
    return out


def _unpack(torch, state: dict) -> dict:
    """The float32 state dict of a :func:`_pack` output."""
    out = {}
    for key, t in state.items():
        if key.endswith(".scale") and key[: -len(".scale")] in state:
            continue
        if t.dtype == torch.int8:
            scale = state[key + ".scale"]
            out[key] = t.float() * scale.view((-1,) + (1,) * (t.ndim - 1))
        else:
            out[key] = t.float()
    return out


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of :func:`train_cnn`; saved with the weights.

    ``epochs`` and ``mlp_epochs`` are passes over the training images; ``threads`` caps torch's
    CPU threads while training; ``seed`` fixes initial weights, shuffling, dropout and the
    augmentation; ``augment`` perturbs the CNN's training batches (:func:`augment_batch`).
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
    augment: bool = False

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

#: Ranges of :func:`augment_batch`, drawn independently per image (grey levels of 0-255 and
#: pixels of the 128x128 network input; the crop of the default set-up is ~500 px, so one input
#: pixel is ~4 frame pixels):
#:
#: - ``brightness``: an offset uniform in +-20 grey levels;
#: - ``contrast``: a gain uniform in [0.75, 1.25] about the image's mean;
#: - ``noise``: Gaussian sensor noise of a sigma uniform in [0, 6] grey levels;
#: - ``blur``: with probability 0.5, a Gaussian blur of sigma uniform in [0.3, 1.2] px
#:   (out-of-focus or motion), else none;
#: - ``shift``: a whole-pixel shift of up to +-4 px in u and v (edges replicated): the camera
#:   or the robot a little away from where the crop was found.
#:
#: The result is clipped to [0, 255] (a real sensor saturates) before the input scaling.
AUGMENT = {
    "brightness": 20.0,
    "contrast": (0.75, 1.25),
    "noise": (0.0, 6.0),
    "blur_p": 0.5,
    "blur_sigma": (0.3, 1.2),
    "shift": 4,
}


def _scale(torch, x, norm: str):
    """Float ``(N, 3, 128, 128)`` grey levels to the network's input scaling, in place."""
    if norm == "image":
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        std = x.std(dim=(1, 2, 3), keepdim=True).clamp_(min=1.0)
        return x.sub_(mean).div_(std)
    return x.sub_(INPUT_SHIFT).div_(INPUT_SCALE)


def augment_batch(x, *, generator=None, ranges: dict | None = None):
    """A perturbed copy of a batch ``x``, ``(B, C, H, W)`` float grey levels 0-255.

    Every image gets its own brightness, contrast, noise, blur and shift drawn from ``ranges``
    (default :data:`AUGMENT`) with the torch ``generator``; the result is clipped to [0, 255].

    Examples
    --------
    >>> import torch
    >>> x = torch.full((4, 3, 16, 16), 100.0)
    >>> y = augment_batch(x, generator=torch.Generator().manual_seed(0))
    >>> y.shape == x.shape, bool((y != x).any()), bool(((y >= 0) & (y <= 255)).all())
    (True, True, True)
    """
    import torch

    r = AUGMENT if ranges is None else {**AUGMENT, **ranges}
    g = generator
    B, C, H, W = x.shape

    def uniform(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    gain = uniform(*r["contrast"], B, 1, 1, 1)
    offset = uniform(-r["brightness"], r["brightness"], B, 1, 1, 1)
    y = (x - mean) * gain + mean + offset
    s = int(r["shift"])
    if s > 0:
        pad = torch.nn.functional.pad(y, (s, s, s, s), mode="replicate")
        du = torch.randint(0, 2 * s + 1, (B,), generator=g)
        dv = torch.randint(0, 2 * s + 1, (B,), generator=g)
        y = torch.stack([pad[b, :, dv[b] : dv[b] + H, du[b] : du[b] + W] for b in range(B)])
    blur = torch.rand(B, generator=g) < r["blur_p"]
    if bool(blur.any()):
        sig = uniform(*r["blur_sigma"], B)
        half = int(np.ceil(3 * r["blur_sigma"][1]))
        t = torch.arange(-half, half + 1, dtype=y.dtype)
        k = torch.exp(-0.5 * (t[None, :] / sig[:, None]) ** 2)
        k = k / k.sum(1, keepdim=True)  # (B, K), one kernel per image
        idx = torch.nonzero(blur).squeeze(1)
        z = y[idx].reshape(1, -1, H, W)  # every image's channels as groups
        kb = k[idx].repeat_interleave(C, 0)
        z = torch.nn.functional.pad(z, (half, half, half, half), mode="replicate")
        z = torch.nn.functional.conv2d(z, kb[:, None, None, :], groups=z.shape[1])
        z = torch.nn.functional.conv2d(z, kb[:, None, :, None], groups=z.shape[1])
        y[idx] = z.reshape(-1, C, H, W)
    sigma = uniform(*r["noise"], B, 1, 1, 1)
    y = y + sigma * torch.randn(y.shape, generator=g)
    return y.clamp_(0.0, 255.0)


def _to_tensor(torch, X: np.ndarray, norm: str = "fixed"):
    """``(N, 128, 128, 3)`` uint8 to ``(N, 3, 128, 128)`` float32, scaled as ``norm`` says."""
    x = torch.from_numpy(np.ascontiguousarray(X)).permute(0, 3, 1, 2).float()
    return x if norm is None else _scale(torch, x, norm)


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

    def save(self, path, *, storage: str = "float32") -> Path:
        """Write the checkpoint (weights and their training configuration).

        ``storage`` (:data:`STORAGES`) is how the weight matrices are kept: ``"float32"`` as
        trained, ``"float16"`` in half the space, or ``"int8"`` in a quarter (each output row
        of a weight scaled by its largest magnitude to 127: 4 bytes a weight become 1, so the
        three joints' networks take ~3 MB instead of ~12). Biases and the MLPs stay float32.
        """
        torch = require_torch()
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        path = Path(path)
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "storage": storage,
                "config": json.dumps(self.config),
                "classifiers": [_pack(torch, net.state_dict(), storage) for net in self.classifiers],
                "regressors": [net.state_dict() for net in self.regressors],
            },
            path,
        )
        return path

    @classmethod
    def load(cls, path) -> CNNModel:
        """Read a checkpoint written by :meth:`save` (``torch.load`` with ``weights_only=True``:
        tensors and plain containers only, never code)."""
        torch = require_torch()
        path = Path(path)
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{path}: cannot read the CNN weights ({exc})") from exc
        if not isinstance(ck, dict) or ck.get("format") not in READABLE_FORMATS:
            raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
        storage = ck.get("storage", "float32")
        if storage not in STORAGES:
            raise ValueError(f"{path}: unknown weight storage {storage!r}")
        config = json.loads(ck["config"])
        dropout = config["train"]["dropout"]
        clf, reg = [], []
        for w, sc, sr in zip(config["windows"], ck["classifiers"], ck["regressors"], strict=True):
            c = make_classifier(w["n_classes"], dropout=dropout, init="torch")
            c.load_state_dict(_unpack(torch, sc))
            r = make_regressor(w["n_classes"], init="torch")
            r.load_state_dict(sr)
            clf.append(c)
            reg.append(r)
        return cls(config, clf, reg)


def _fit(
    torch,
    net,
    X,
    target,
    loss_fn,
    *,
    lr,
    momentum,
    batch,
    epochs,
    gen,
    progress,
    desc,
    optimizer="sgd",
    transform=None,
    log=None,
):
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
            xb = X[idx] if transform is None else transform(X[idx])
            loss = loss_fn(net(xb), target[idx])
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / n)
        if progress:
            it.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
        if log is not None:
            print(f"{desc} epoch {len(losses)}/{epochs} loss {losses[-1]:.5f}", file=log, flush=True)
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
    log=None,
    pretrained: CNNModel | None = None,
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
    progress : bool
        Show progress bars.
    log : text stream, optional
        Gets one line per epoch (network, epoch, mean training loss).
    pretrained : CNNModel, optional
        Keep this model's CNNs (and its crop and class windows) and train only the MLPs, on the
        same held-out frames when the images and ``seed`` are the ones it was trained with: the
        MLP is cheap, its settings can be studied without the hours of CNN training. The
        ``config`` CNN settings are then not used; the checkpoint records the CNN's own.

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
    if pretrained is not None:
        if pretrained.n_joints != robot.n_joints:
            raise ValueError(f"pretrained: {pretrained.n_joints} joints, the robot has {robot.n_joints}")
        if crop is not None and tuple(crop) != pretrained.crop:
            raise ValueError(f"crop {tuple(crop)} differs from the pretrained model's {pretrained.crop}")
        crop = pretrained.crop
    if crop is None:
        crop = find_crop(images)
    if X is None:
        X = np.stack([preprocess(im, crop) for im in images])
    windows = class_windows(robot.q_min, robot.q_max, config.step_deg) if pretrained is None else pretrained.windows
    old_threads = torch.get_num_threads()
    torch.set_num_threads(min(config.threads, old_threads))
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        gen = torch.Generator().manual_seed(config.seed)
        # with augmentation the images stay grey levels and are scaled batch by batch, after
        # they are perturbed
        Xt = _to_tensor(torch, X, None if config.augment else config.input_norm)
        # the MLP learns from the CNN's probabilities on frames the CNN did not see: on its own
        # training frames the CNN is over-confident, and the MLP would learn nothing of its errors
        n_hold = round(config.mlp_holdout * len(Xt))
        order = np.random.default_rng(config.seed).permutation(len(Xt))
        i_cnn, i_mlp = (order[n_hold:], order[:n_hold]) if n_hold >= 1 else (order, order)
        X_cnn, X_mlp = Xt[torch.from_numpy(i_cnn)], Xt[torch.from_numpy(i_mlp)]
        transform = None
        if config.augment:
            X_mlp = _scale(torch, X_mlp, config.input_norm)  # the MLP sees the CNN on clean frames

            def transform(xb):
                return _scale(torch, augment_batch(xb, generator=gen), config.input_norm)

        clfs, regs, hist_c, hist_m = [], [], [], []
        ce = torch.nn.functional.cross_entropy
        mse = torch.nn.functional.mse_loss
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)  # dropout masks
            for j, w in enumerate(windows):
                if pretrained is not None:
                    clf = pretrained.classifiers[j]
                    hist_c.append([])
                else:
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
                            transform=transform,
                            log=log,
                        )
                    )
                clf.eval()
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
                        log=log,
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
        "augment_ranges": AUGMENT if config.augment else None,
        "images": len(X),
        "images_cnn": len(i_cnn),
        "images_mlp": len(i_mlp),
        "source": source or {},
        "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu, 2),
        "final_cnn_loss": [h[-1] for h in hist_c] if pretrained is None else pretrained.config["final_cnn_loss"],
        "final_mlp_loss": [h[-1] for h in hist_m],
    }
    if pretrained is not None:
        # the CNNs are the pretrained model's: keep their settings, data and cost on record
        cnn_keys = ("step_deg", "epochs", "lr", "batch", "momentum", "dropout", "optimizer", "init", "input_norm")
        cnn_keys += ("augment",)
        cfg["train"].update({k: pretrained.config["train"].get(k) for k in cnn_keys})
        cfg["augment_ranges"] = pretrained.config.get("augment_ranges")
        cfg["cnn_from"] = {
            k: pretrained.config.get(k)
            for k in ("time", "train", "images", "images_cnn", "source", "seconds", "cpu_seconds", "cnn_from")
        }
    history = {"cnn_loss": hist_c, "mlp_loss": hist_m, "seconds": seconds, "cpu_seconds": cpu}
    return CNNModel(cfg, clfs, regs), history
