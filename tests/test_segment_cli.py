"""``poseflex segment``: a dataset's images or a video in, a dataset of masks out (SPEC 5, 6)."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from poseflex_classic.cli import main
from poseflex_classic.flex.io.dataset import FlexDataset, load_mask
from poseflex_classic.flex.segment import iou
from poseflex_classic.flex.sim.simulate import write_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("seg") / "ds", n=3, seed=2)


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_segment_dataset_writes_masks_and_reasons(dataset, tmp_path, capsys):
    ds = tmp_path / "in"
    (ds / "images").mkdir(parents=True)
    for f in ("scene.yaml", "camera.yaml", "poses.csv"):
        (ds / f).write_bytes((dataset / f).read_bytes())
    for name in ("00000", "00001", "00002"):
        (ds / "images" / f"{name}.png").write_bytes((dataset / "images" / f"{name}.png").read_bytes())
    cv2.imwrite(str(ds / "images" / "00003.png"), np.zeros((240, 320, 3), np.uint8))  # wrong size
    cv2.imwrite(str(ds / "images" / "00004.png"), np.full((480, 640, 3), 128, np.uint8))  # grey
    cv2.imwrite(str(ds / "images" / "00005.png"), np.zeros((480, 640, 3), np.uint8))  # black
    (ds / "images" / "00006.png").write_text("not a png")
    out = tmp_path / "out"
    assert main(["segment", str(ds), "--out", str(out), "--no-progress"]) == 0
    rows = {r["frame"]: r["status"] for r in _rows(out / "segment.csv")}
    assert [rows[n] for n in ("00000", "00001", "00002")] == ["ok"] * 3
    assert rows["00003"] == "bad-frame: 00003: image is 320x240, camera is 640x480"
    assert rows["00004"] == rows["00005"] == "no-arm"
    assert rows["00006"].startswith("bad-frame: 00006: ")
    assert not (out / "masks" / "00003.png").exists()
    for name in ("00000", "00001", "00002"):
        raw = cv2.imread(str(out / "masks" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint8 and set(np.unique(raw)) <= {0, 255}
        truth = load_mask(dataset / "masks" / f"{name}.png")
        assert iou(raw > 0, truth) > 0.9
    assert FlexDataset(out).frames[:3] == ["00000", "00001", "00002"]  # a dataset any method reads
    assert (out / "poses.csv").read_bytes() == (ds / "poses.csv").read_bytes()
    assert "segmented 3 of 7 frames" in capsys.readouterr().err


def test_segment_video(dataset, tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    assert vw.isOpened()
    for name in ("00000", "00001", "00002"):
        vw.write(cv2.imread(str(dataset / "images" / f"{name}.png")))
    vw.release()
    out = tmp_path / "out"
    assert main(["segment", str(path), "--out", str(out), "--scene", str(dataset / "scene.yaml"), "--no-progress"]) == 0
    assert [r["status"] for r in _rows(out / "segment.csv")] == ["ok"] * 3
    for name in ("00000", "00001", "00002"):
        got = load_mask(out / "masks" / f"{name}.png")
        assert iou(got, load_mask(dataset / "masks" / f"{name}.png")) > 0.9


def test_segment_bad_inputs_exit_2(dataset, tmp_path, capsys):
    bad = tmp_path / "bad.avi"
    bad.write_text("junk")
    scene = str(dataset / "scene.yaml")
    for argv, msg in (
        ([str(bad), "--scene", scene], "cannot open as a video"),
        ([str(bad)], "needs --scene"),
        ([str(tmp_path / "missing")], "no such dataset folder or video file"),
    ):
        assert main(["segment", *argv, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
