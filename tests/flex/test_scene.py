import numpy as np
import pytest

from poseflex_classic.flex.model.scene import default_scene, read_scene, write_scene


def test_scene_round_trip_and_layout(tmp_path):
    sc = default_scene()
    path = write_scene(tmp_path, sc)
    text = path.read_text().splitlines()
    assert text[0] == "camera: camera.yaml"
    assert text[1].startswith("T_cam_robot: [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.5]")
    assert text[2:] == [
        "arm:",
        "  proximal_length: 5.0",
        "  segment_lengths: [18.0, 16.0]",
        "  tip_length: 6.0",
        "  radius: 2.0",
        "  bend_limit: 1.8849555921538759",  # SPEC's defaults, 0.6 pi and pi / 2, written out
        "  yaw_limit: 1.5707963267948966",
    ]
    back = read_scene(path)
    np.testing.assert_allclose(back.T_cam_robot, sc.T_cam_robot)
    assert back.arm == sc.arm and back.camera == sc.camera
    assert read_scene(tmp_path).arm == sc.arm  # a folder works too


def _write(tmp_path, body):
    write_scene(tmp_path, default_scene())
    p = tmp_path / "scene.yaml"
    p.write_text(body)
    return p


@pytest.mark.parametrize(
    "body, word",
    [
        ("camera: camera.yaml\narm: {segment_lengths: [1.0], radius: 1.0}\n", "T_cam_robot"),
        ("camera: camera.yaml\nT_cam_robot: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\narm: {segment_lengths: [1.0], radius: 1.0}\n", "shape"),
        ("camera: camera.yaml\nT_cam_robot: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\narm: {radius: 1.0}\n", "segment_lengths"),
        ("camera: camera.yaml\nT_cam_robot: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\narm: {segment_lengths: [1.0], radius: -1}\n", "radius"),
        ("camera: missing.yaml\nT_cam_robot: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\narm: {segment_lengths: [1.0], radius: 1}\n", "missing.yaml"),
        ("camera: [unclosed\n", "YAML"),
    ],
)
def test_bad_scene_names_file_and_problem(tmp_path, body, word):
    p = _write(tmp_path, body)
    with pytest.raises(ValueError, match=word) as info:
        read_scene(p)
    assert ".yaml" in str(info.value)


def test_joint_limits_round_trip_through_the_scene_file(tmp_path):
    import dataclasses

    from poseflex_classic.flex.model.scene import default_scene, read_scene, write_scene

    scene = default_scene()
    arm = dataclasses.replace(scene.arm, bend_limit=1.2, yaw_limit=0.3)
    back = read_scene(write_scene(tmp_path, scene.replace(arm=arm)))
    assert (back.arm.bend_limit, back.arm.yaw_limit) == (1.2, 0.3)
