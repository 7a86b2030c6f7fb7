"""The serial-arm paper's learned baseline: a small CNN classifying one joint angle into bins,
and an MLP regressing the angle from the class probabilities.

Per joint (the paper trains one network per joint):

- CNN on a 128x128x3 image: Conv 3x3 (16, valid) - MaxPool 2 - Dropout - Conv 3x3 (64, valid) -
  MaxPool 2 - Dropout - Conv 3x3 (64, same) - MaxPool 2 - Dropout - Flatten (15 x 15 x 64 =
  14,400) - Dense 64 - Dense ``n_classes`` (12 classes of 15 degrees). Sizes: 128 -> 126 -> 63 ->
  61 -> 30 -> 30 -> 15. ReLU after every convolution and the hidden dense layer (the paper does not
  name its activations; ReLU is the usual choice). Dropout 0.25 by default: the paper does not
  give its rate either.
- MLP ``n_classes`` -> 6 -> 8 -> 1 (ReLU hidden, linear output) from the softmax probabilities to
  the joint angle, normalised to [0, 1] over the joint's class window (see
  :class:`~poseflex_classic.cnn.data.ClassWindow`).

With 12 classes the parameter counts are the paper's: 448; 9,280; 36,928; 921,664; 780 for the
CNN and 78; 56; 9 for the MLP (:data:`PAPER_PARAM_COUNTS`).

Torch is imported when a model is first built (:func:`make_classifier`, :func:`make_regressor`),
so this module imports without it.
"""

from __future__ import annotations

from functools import cache

from ._torch import require_torch

__all__ = [
    "INITS",
    "INPUT_SIZE",
    "PAPER_PARAM_COUNTS",
    "layer_param_counts",
    "make_classifier",
    "make_regressor",
]

#: The network's input: 128 x 128 pixels, 3 channels.
INPUT_SIZE = 128
#: Parameters per weighted layer in the paper (CNN layers, then the MLP's), for 12 classes.
PAPER_PARAM_COUNTS = {
    "cnn": (448, 9280, 36928, 921664, 780),
    "mlp": (78, 56, 9),
}


@cache
def _classes():
    torch = require_torch()
    nn = torch.nn

    class JointClassifier(nn.Module):
        """The paper's CNN; ``forward`` takes ``(B, 3, 128, 128)`` float and returns logits."""

        def __init__(self, n_classes: int = 12, dropout: float = 0.25) -> None:
            super().__init__()
            self.features = nn.Sequential(
                nn.Conv2d(3, 16, 3),  # 128 -> 126
                nn.ReLU(),
                nn.MaxPool2d(2),  # -> 63
                nn.Dropout(dropout),
                nn.Conv2d(16, 64, 3),  # -> 61
                nn.ReLU(),
                nn.MaxPool2d(2),  # -> 30
                nn.Dropout(dropout),
                nn.Conv2d(64, 64, 3, padding=1),  # same -> 30
                nn.ReLU(),
                nn.MaxPool2d(2),  # -> 15
                nn.Dropout(dropout),
                nn.Flatten(),  # 15 * 15 * 64 = 14,400
            )
            self.head = nn.Sequential(nn.Linear(14400, 64), nn.ReLU(), nn.Linear(64, n_classes))

        def forward(self, x):
            return self.head(self.features(x))

    class AngleRegressor(nn.Module):
        """The paper's MLP: class probabilities ``(B, n_classes)`` to a normalised angle ``(B,)``."""

        def __init__(self, n_classes: int = 12) -> None:
            super().__init__()
            self.net = nn.Sequential(nn.Linear(n_classes, 6), nn.ReLU(), nn.Linear(6, 8), nn.ReLU(), nn.Linear(8, 1))

        def forward(self, p):
            return self.net(p).squeeze(-1)

    return JointClassifier, AngleRegressor


#: Initial weights: ``"glorot"`` (Glorot-uniform weights, zero biases: the Keras defaults, which
#: the paper's layer names suggest it used) or ``"torch"`` (PyTorch's own defaults).
INITS = ("glorot", "torch")


def _build(torch, cls, args, seed, init):
    if init not in INITS:
        raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
    if seed is None:
        return _init(torch, cls(*args), init)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return _init(torch, cls(*args), init)


def _init(torch, net, init):
    if init == "glorot":
        for m in net.modules():
            if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
                torch.nn.init.xavier_uniform_(m.weight)
                torch.nn.init.zeros_(m.bias)
    return net


def make_classifier(n_classes: int = 12, *, dropout: float = 0.25, seed: int | None = None, init: str = "glorot"):
    """A fresh :class:`JointClassifier` (a ``torch.nn.Module``); ``seed`` fixes its initial weights,
    ``init`` their scheme (:data:`INITS`)."""
    if int(n_classes) < 2:
        raise ValueError(f"n_classes must be >= 2, got {n_classes}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    torch = require_torch()
    cls, _ = _classes()
    return _build(torch, cls, (int(n_classes), float(dropout)), seed, init)


def make_regressor(n_classes: int = 12, *, seed: int | None = None, init: str = "torch"):
    """A fresh :class:`AngleRegressor` (a ``torch.nn.Module``). PyTorch's initial weights by
    default: with Glorot's, the tiny MLP often starts with dead ReLUs and fits worse."""
    if int(n_classes) < 2:
        raise ValueError(f"n_classes must be >= 2, got {n_classes}")
    torch = require_torch()
    _, cls = _classes()
    return _build(torch, cls, (int(n_classes),), seed, init)


def layer_param_counts(module) -> tuple[int, ...]:
    """Parameters of each weighted layer (weights plus biases), in order."""
    counts = []
    for m in module.modules():
        own = list(m.parameters(recurse=False))
        if own:
            counts.append(sum(p.numel() for p in own))
    return tuple(counts)
