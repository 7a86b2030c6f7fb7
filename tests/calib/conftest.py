"""Shared fixtures of the calibration tests: the real data folder and a rendered synthetic set."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import calib
from calib._render import random_board_poses, render_board_view
from poseflex_classic.camera import Camera


def shared_data_dir() -> Path:
    env = os.environ.get("POSEFLEX_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data():
    def get(sub: str) -> Path:
        p = shared_data_dir() / sub
        if not p.is_dir():
            pytest.skip(
                f"real test data {p} is absent (set POSEFLEX_SHARED_DATA or add ../shared/data)"
            )
        return p

    return get


MILD = Camera.from_focal(260.0, 320, 240, dist=(-0.12, 0.05, 0, 0, 0), name="mild")
BOARD = calib.parse_board("chessboard:7x5:14")


@pytest.fixture(scope="session")
def mild_views():
    """16 rendered views of a 7x5 chessboard through a mildly distorted 320x240 camera."""
    poses = random_board_poses(MILD, BOARD, 16, rng=1, tilt=0.6, fill=0.6, spread=0.7)
    images = [
        render_board_view(MILD, BOARD, T, rng=i, noise_sigma=1.0) for i, T in enumerate(poses)
    ]
    return MILD, BOARD, poses, images


@pytest.fixture(scope="session")
def mild_image_dir(tmp_path_factory, mild_views):
    import cv2

    _camera, _board, _, images = mild_views
    d = tmp_path_factory.mktemp("mild")
    for i, im in enumerate(images[:10]):
        cv2.imwrite(str(d / f"view{i:02d}.png"), im)
    return d


def rms(a) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a**2)))
