"""The CNN+MLP baseline: the paper's layer sizes, shapes, a short training run, checkpoints, the
estimator and the missing-torch message."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.cnn.data import class_windows
from poseflex_classic.markers.robot import default_robot

torch = pytest.importorskip("torch")

from poseflex_classic.cnn.model import (  # noqa: E402
    PAPER_PARAM_COUNTS,
    layer_param_counts,
    make_classifier,
    make_regressor,
)


@pytest.fixture(scope="module", autouse=True)
def _two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(min(2, old))
    yield
    torch.set_num_threads(old)


def test_parameter_counts_match_the_paper():
    assert layer_param_counts(make_classifier(12)) == PAPER_PARAM_COUNTS["cnn"]
    assert layer_param_counts(make_regressor(12)) == PAPER_PARAM_COUNTS["mlp"]
    assert PAPER_PARAM_COUNTS["cnn"] == (448, 9280, 36928, 921664, 780)
    assert PAPER_PARAM_COUNTS["mlp"] == (78, 56, 9)


def test_forward_shapes():
    clf, reg = make_classifier(12, seed=0).eval(), make_regressor(12, seed=0).eval()
    x = torch.zeros(2, 3, 128, 128)
    assert clf.features(x).shape == (2, 14400)
    logits = clf(x)
    assert logits.shape == (2, 12)
    assert reg(torch.softmax(logits, 1)).shape == (2,)
    assert make_classifier(36)(x).shape == (2, 36)


def test_class_windows_cover_the_joint_ranges():
    r = default_robot()
    for step, n in ((20.0, 9), (15.0, 12), (10.0, 18), (5.0, 36)):
        ws = class_windows(r.q_min, r.q_max, step)
        assert [w.n_classes for w in ws] == [n] * 3
        for w, lo, hi in zip(ws, r.q_min, r.q_max, strict=True):
            assert w.lo <= lo + 1e-12 and w.lo + w.width >= hi - 1e-12
            assert np.isclose(w.step, np.deg2rad(step))
