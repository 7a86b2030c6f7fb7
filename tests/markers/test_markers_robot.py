"""robot.yaml: SPEC layout, round trip, and models that contradict themselves."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from poseflex_classic.cli import main
from poseflex_classic.markers.robot import (
    MarkerSpec,
    Robot,
    default_robot,
    marker_corners,
    read_robot,
    write_robot,
)


def test_default_robot_is_the_papers_arm():
    r = default_robot()
    assert r.camera.size == (1280, 960)
    assert r.camera.fx == pytest.approx(1014.35) and r.camera.fy == pytest.approx(1014.35)
    np.testing.assert_allclose(r.camera.dist[:4], [-0.3184, 0.1718, -0.0086, 0.0024])
    assert r.dictionary == "DICT_4X4_50"
    links = {m.id: m.link for m in r.markers}
    assert [links[i] for i in range(6)] == [1, 1, 1, 2, 2, 3]
    assert all(m.size == 10.0 for m in r.markers)
    assert r.T_cam_base is None and any(m.link == 0 for m in r.markers)
    # about 70 cm from the working centre
    T = default_robot(known_base=True).T_cam_base
    assert np.linalg.norm(T[:3, 3] - T[:3, :3] @ -np.array([75.0, 0, 70])) == pytest.approx(
        700, rel=0.01
    )


def test_marker_corners_follow_spec_order():
    np.testing.assert_allclose(
        marker_corners(4.0), [[-2, 2, 0], [2, 2, 0], [2, -2, 0], [-2, -2, 0]]
    )


def test_round_trip_keeps_everything(tmp_path):
    r = default_robot(22.0, 600.0, known_base=True)
    path = write_robot(tmp_path, r, provenance={"made_by": "test"})
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == ["camera", "T_cam_base", "dh", "tool", "dictionary", "markers"]
    assert set(doc["dh"][0]) >= {"a", "alpha", "d", "theta_offset"}
    assert set(doc["markers"][0]) == {"id", "link", "size", "T_link_marker"}
    back = read_robot(tmp_path)
    np.testing.assert_array_equal(back.dh, r.dh)
    np.testing.assert_array_equal(back.T_cam_base, r.T_cam_base)
    np.testing.assert_array_equal(back.tool, r.tool)
    np.testing.assert_array_equal(back.q_min, r.q_min)
    assert back.camera == r.camera
    assert back.marker_ids == r.marker_ids
    for a, b in zip(back.markers, r.markers, strict=True):
        assert (a.link, a.size) == (b.link, b.size)
        np.testing.assert_array_equal(a.T_link_marker, b.T_link_marker)


def test_spec_example_without_optional_keys_reads(tmp_path):
    write_robot(tmp_path, default_robot())  # for the camera file
    (tmp_path / "robot.yaml").write_text(
        "camera: camera.yaml\n"
        "T_cam_base: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 500], [0, 0, 0, 1]]\n"
        "dh:\n"
        "  - {a: 0.0, alpha: 1.5707963, d: 60.0, theta_offset: 0.0}\n"
        "  - {a: 80.0, alpha: 0.0, d: 0.0, theta_offset: 0.0}\n"
        "dictionary: DICT_4X4_50\n"
        "markers:\n"
        "  - {id: 0, link: 2, size: 10.0, T_link_marker: "
        "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}\n"
    )
    r = read_robot(tmp_path / "robot.yaml")
    assert r.n_joints == 2
    np.testing.assert_array_equal(r.tool, np.eye(4))
    np.testing.assert_allclose(r.q_min, -np.pi)


def _markers(*specs):
    return tuple(MarkerSpec(i, link, 10.0, np.eye(4)) for i, link in specs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"markers": _markers((0, 0), (0, 1))}, "listed twice"),
        ({"markers": _markers((0, 0), (1, 4))}, "link 4 does not exist"),
        ({"markers": _markers((1, 1))}, "no marker is on the base"),
        ({"markers": _markers((0, 0), (60, 1))}, "not in DICT_4X4_50"),
        ({"markers": _markers((0, 0)), "dictionary": "DICT_NOPE"}, "unknown ArUco dictionary"),
        (
            {"markers": _markers((0, 0)), "q_min": [0.0, 0.0, 1.0], "q_max": [1.0, 1.0, 0.5]},
            "joint 3",
        ),
    ],
)
def test_contradictions_raise_value_error(kwargs, message):
    base = default_robot()
    kw = {"camera": base.camera, "dh": base.dh}
    kw.update(kwargs)
    with pytest.raises(ValueError, match=message):
        Robot(**kw)


def test_bad_transform_is_named():
    with pytest.raises(ValueError, match="marker 3: T_link_marker"):
        MarkerSpec(3, 1, 10.0, np.diag([1.0, 1.0, -1.0, 1.0]))


def test_contradicting_file_is_one_error_line_exit_2(tmp_path, capsys):
    ds = tmp_path / "ds"
    write_robot(ds, default_robot())
    text = (ds / "robot.yaml").read_text().replace("{id: 4, link: 2", "{id: 3, link: 2")
    (ds / "robot.yaml").write_text(text)
    (ds / "images").mkdir()
    assert main(["estimate", "markers", str(ds)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot.yaml" in err[0] and "marker id 3 is listed twice" in err[0]
