"""``poseflex simulate|estimate|evaluate markers`` end to end on a tiny dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from poseflex_classic.cli import main
from poseflex_classic.markers.dataset import read_estimate_csv, read_joints_csv, trajectory


def _simulate_argv(out):
    """A tiny j3 dataset: 3 frames, 22 mm markers at 60 cm, seed 4."""
    opts = "--experiment j3 --n 3 --marker-size 22 --distance 600 --seed 4 --no-progress"
    return ["simulate", "markers", "--out", str(out), *opts.split()]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("markers") / "ds"
    assert main(_simulate_argv(out)) == 0
    return out


def test_simulate_writes_a_spec_dataset(dataset, tmp_path):
    assert (dataset / "robot.yaml").exists() and (dataset / "camera.yaml").exists()
    assert sorted(p.name for p in (dataset / "images").iterdir()) == [
        "00000.png",
        "00001.png",
        "00002.png",
    ]
    frames, q = read_joints_csv(dataset / "joints.csv")
    assert frames == ["00000", "00001", "00002"] and q.shape == (3, 3)
    assert (dataset / "joints.csv").read_text().splitlines()[0] == "frame,q_1,q_2,q_3"
    again = tmp_path / "again"
    assert main(_simulate_argv(again)) == 0
    for name in ("00000.png", "00002.png"):
        assert (again / "images" / name).read_bytes() == (dataset / "images" / name).read_bytes()
    assert (again / "joints.csv").read_bytes() == (dataset / "joints.csv").read_bytes()


def test_estimate_and_evaluate(dataset, tmp_path, capsys):
    # one unreadable image: its row stays, with a reason
    (dataset / "images" / "00003.png").write_bytes(b"not a png")
    out = tmp_path / "est.csv"
    assert main(["estimate", "markers", str(dataset), "--out", str(out), "--no-progress"]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "frame,q_1,q_2,q_3,ee_x,ee_y,ee_z,markers,status"
    est = read_estimate_csv(out)
    assert est["status"] == ["ok", "ok", "ok", "unreadable-image"]
    _, q = read_joints_csv(dataset / "joints.csv")
    assert np.rad2deg(np.abs(est["q"][:3] - q)).max() < 0.5
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                "markers",
                "--truth",
                str(dataset / "joints.csv"),
                "--pred",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    m = json.loads(capsys.readouterr().out)
    assert m["frames"] == 3 and m["failed"] == 0
    assert all(j["mae_deg"] < 0.5 for j in m["joints"])
    assert m["ee_mean_mm"] < 1.5
    assert (
        main(["evaluate", "markers", "--truth", str(dataset / "joints.csv"), "--pred", str(out)])
        == 0
    )
    text = capsys.readouterr().out
    assert "MAE deg" in text and "ArUco-PnP (paper)" in text
    per_frame = tmp_path / "per_frame.csv"
    argv = [
        "estimate",
        "markers",
        str(dataset),
        "--out",
        str(per_frame),
        "--per-frame-base",
        "--method",
        "per-marker",
        "--no-progress",
    ]
    assert main(argv) == 0
    assert read_estimate_csv(per_frame)["status"][3] == "unreadable-image"
    (dataset / "images" / "00003.png").unlink()


def test_bad_usage_exits_2(tmp_path, capsys):
    assert main(["simulate", "markers", "--out", str(tmp_path), "--marker-size", "5"]) == 2
    assert "--marker-size" in capsys.readouterr().err
    assert main(["estimate", "markers", str(tmp_path / "missing")]) == 2
    assert main(["estimate", "markers", str(tmp_path), "--method", "nope"]) == 2


def test_trajectories_sweep_one_joint():
    for j, name in enumerate(("j1", "j2", "j3")):
        q = trajectory(name, 21, rng=0)
        spans = np.ptp(q, axis=0)
        assert np.argmax(spans) == j and spans[j] > np.deg2rad(60)
    with pytest.raises(ValueError, match="experiment"):
        trajectory("j9", 3)
