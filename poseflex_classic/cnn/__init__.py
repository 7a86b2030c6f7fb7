"""The serial-arm paper's learned baseline, CNN+MLP, as a small honest comparison (torch optional).

Per joint, a CNN classifies a 128x128x3 view of the arm into angle bins (12 of 15 degrees by
default) and an MLP regresses the angle from the class probabilities (:mod:`.model`). Training
images come from the marker simulator with and without the markers (:mod:`.data`); training,
checkpoints and prediction are in :mod:`.train`, the ``cnn`` estimator of ``estimate markers`` in
:mod:`.estimator`, per-class precision/recall/F-score in :mod:`.metrics`, and the ``poseflex
bench`` section and the step-size study in :mod:`.bench`.

Torch is imported only when a network is built or run; without it those calls raise
:class:`TorchMissingError` with the install hint ``pip install 'poseflex-classic[torch]'``.

Public entry points::

    from poseflex_classic.cnn import TrainConfig, train_cnn, CNNModel, CNNEstimator
"""

from ._torch import INSTALL_HINT, TorchMissingError, require_torch
from .data import ClassWindow, class_windows, find_crop, preprocess, render_training_set
from .estimator import CNNEstimator
from .metrics import classification_report
from .train import CNNModel, TrainConfig, train_cnn

__all__ = [
    "INSTALL_HINT",
    "CNNEstimator",
    "CNNModel",
    "ClassWindow",
    "TorchMissingError",
    "TrainConfig",
    "class_windows",
    "classification_report",
    "find_crop",
    "preprocess",
    "render_training_set",
    "require_torch",
    "train_cnn",
]
