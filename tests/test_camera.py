import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from poseflex_classic.camera import (
    Camera,
    as_transform,
    invert_transform,
    project_points,
    read_camera,
    transform_points,
    undistort_points,
    write_camera,
)
from poseflex_classic.flex.model.scene import default_scene

CAM = default_scene().camera


@given(st.floats(-1.0, 1.0), st.floats(-0.8, 0.8), st.floats(1.0, 80.0))
def test_projection_round_trip(x, y, z):
    p = np.array([[x * z, y * z, z]])
    uv = project_points(CAM, p)
    np.testing.assert_allclose(undistort_points(CAM, uv), [[x, y]], atol=1e-8)


def test_projection_matches_pinhole_without_distortion():
    cam = Camera.from_focal(500.0, 640, 480)
    uv = project_points(cam, [[10.0, -5.0, 100.0]])
    np.testing.assert_allclose(uv, [[319.5 + 50.0, 239.5 - 25.0]])


def test_points_behind_camera_are_nan():
    uv = project_points(CAM, [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_transforms_invert():
    T = default_scene().T_cam_robot
    p = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(invert_transform(T), transform_points(T, p)), p, atol=1e-12)


@pytest.mark.parametrize("fmt", ["ros", "opencv"])
def test_camera_file_round_trip(tmp_path, fmt):
    cam = Camera(np.array([[310.5, 0.5, 320.1], [0, 309.0, 241.2], [0, 0, 1]]), [-0.2, 0.03, 1e-3, -2e-3, 0.001], 640, 480, "scope")
    path = write_camera(tmp_path / "cam.yaml", cam, format=fmt, provenance={"board": "chessboard:9x6:25"})
    back = read_camera(path)
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)
    assert back.size == cam.size
    assert "board: chessboard:9x6:25" in path.read_text()


def test_ros_file_layout(tmp_path):
    path = write_camera(tmp_path / "c.yaml", CAM)
    import yaml

    doc = yaml.safe_load(path.read_text())
    assert set(doc) == {
        "image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
        "distortion_coefficients", "rectification_matrix", "projection_matrix",
    }
    assert doc["camera_matrix"]["rows"] == 3 and doc["projection_matrix"]["cols"] == 4
    assert doc["distortion_model"] == "plumb_bob"


def test_reads_real_opencv_file(shared_data):
    cam = read_camera(shared_data / "opencv_aruco_charuco_tutorial" / "tutorial_camera_params.yml", image_size=(640, 480))
    assert cam.fx == pytest.approx(628.158) and cam.cy == pytest.approx(260.908)
    np.testing.assert_allclose(cam.dist, [0.0995485, -0.206384, 0.00754589, 0.00336531, 0])


@pytest.mark.parametrize(
    "text, word",
    [
        ("image_width: 640\n", "missing key"),
        ("[1, 2]\n", "mapping"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2]}\n", "camera_matrix"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [0, 0, 1, 0, 1, 1, 0, 0, 1]}\n", "fx"),
    ],
)
def test_bad_camera_file_names_the_file(tmp_path, text, word):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match=word) as info:
        read_camera(p)
    assert "bad.yaml" in str(info.value)


def test_missing_camera_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.yaml"):
        read_camera(tmp_path / "nope.yaml")


@pytest.mark.parametrize("T", [np.eye(3), np.diag([1, 1, -1, 1.0]), [[1, 0, 0, 0]] * 4])
def test_bad_transform(T):
    with pytest.raises(ValueError, match="T"):
        as_transform(T)


@pytest.mark.parametrize(
    "dist", [[-0.22, 0.035, 0, 0, 0], [0.1, -0.2, 0.003, -0.002, 0.05], [0.1, -0.2, 0.003, -0.002, 0.05, 0.01, 0.002, 0.001]]
)
def test_fast_projection_equals_opencv(dist):
    from poseflex_classic.camera import project_points_fast

    cam = Camera(np.array([[300.0, 0.2, 320], [0, 305, 240], [0, 0, 1]]), dist, 640, 480)
    p = np.random.default_rng(1).uniform([-30, -20, 5], [30, 20, 60], (500, 3))
    np.testing.assert_allclose(project_points_fast(cam, p), project_points(cam, p), atol=1e-7)
