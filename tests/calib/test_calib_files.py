import json

import numpy as np
import pytest

import calib
from calib import read_camera_file, write_calibration
from poseflex_classic.camera import Camera


@pytest.fixture(scope="module")
def cal(mild_views):
    _camera, board, _, images = mild_views
    dets = [calib.detect_board(im, board, source=f"v{i}.png") for i, im in enumerate(images[:8])]
    return calib.calibrate(dets, board, name="synthetic")


@pytest.mark.parametrize("fmt", ["ros", "opencv", "json"])
def test_round_trip_keeps_the_camera_and_records_provenance(tmp_path, cal, fmt):
    path = write_calibration(
        tmp_path / f"cam.{fmt}", cal, format=fmt, command="poseflex calibrate x"
    )
    back = read_camera_file(path)
    assert back.size == cal.camera.size and back.name == "synthetic"
    assert np.allclose(back.K, cal.camera.K, rtol=1e-9)
    assert np.allclose(back.dist, cal.camera.dist, rtol=1e-9, atol=1e-12)
    text = path.read_text()
    for fact in ("poseflex-classic", "chessboard:7x5:14", "v0.png", "poseflex calibrate x"):
        assert fact in text
    if fmt == "json":
        doc = json.loads(text)
        assert doc["provenance"]["images_used"][0] == "v0.png" and "fx" in doc["std"]


def test_bad_json_names_the_file(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text('{"image_width": 10}')
    with pytest.raises(ValueError, match=r"cam\.json: missing key 'image_height'"):
        read_camera_file(p)
    with pytest.raises(ValueError, match="format must be one of"):
        write_calibration(tmp_path / "x", Camera.from_focal(1.0, 2, 2), format="xml")
