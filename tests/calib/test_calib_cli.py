import subprocess
import sys
from pathlib import Path

import numpy as np

from poseflex_classic.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_calibrate_writes_a_camera_and_a_report(mild_image_dir, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    (mild_image_dir / "broken.png").write_bytes(b"not an image")
    try:
        rc = main(
            [
                "calibrate",
                str(mild_image_dir),
                "--board",
                "chessboard:7x5:14",
                "--out",
                str(out),
                "--report-dir",
                str(tmp_path / "r"),
                "--no-progress",
            ]
        )
    finally:
        (mild_image_dir / "broken.png").unlink()
    assert rc == 0
    cap = capsys.readouterr()
    assert "broken.png: unreadable" in cap.err and "broken.png: unreadable" in cap.out
    assert "board found in 10 of 11 images" in cap.out
    from calib import read_camera_file

    cam = read_camera_file(out)
    assert abs(cam.fx / 260.0 - 1) < 0.01
    assert (tmp_path / "r" / "report.txt").is_file() and (
        tmp_path / "r" / "calib_coverage.png"
    ).is_file()


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "poseflex_classic", *args], cwd=ROOT, capture_output=True, text=True
    )


def test_wrong_board_size_is_one_line_and_exit_2(mild_image_dir, tmp_path):
    r = _run(
        "calibrate",
        str(mild_image_dir),
        "--board",
        "chessboard:8x5:14",
        "--out",
        str(tmp_path / "c.yaml"),
        "--quiet",
        "--no-progress",
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("poseflex: error: board not found")
    assert "inner corners" in lines[0]


def test_contradicting_board_spec_and_too_few_views_exit_2(mild_image_dir, tmp_path):
    r = _run(
        "calibrate",
        str(mild_image_dir),
        "--board",
        "charuco:5x7:40:45:DICT_6X6_250",
        "--out",
        str(tmp_path / "c.yaml"),
    )
    assert r.returncode == 2 and "marker_mm (45) must be smaller" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    two = sorted(mild_image_dir.glob("*.png"))[:2]
    r = _run(
        "calibrate",
        *map(str, two),
        "--board",
        "chessboard:7x5:14",
        "--out",
        str(tmp_path / "c.yaml"),
        "--no-progress",
    )
    assert r.returncode == 2 and "too few usable views: 2 of 2" in r.stderr


def test_board_command_writes_true_scale_files(tmp_path, capsys):
    import yaml
    from PIL import Image

    rc = main(
        [
            "board",
            "--board",
            "chessboard:9x6:20",
            "--out",
            str(tmp_path / "b"),
            "--dpi",
            "100",
            "--margin-mm",
            "10",
        ]
    )
    assert rc == 0
    info = yaml.safe_load((tmp_path / "b.yaml").read_text())
    assert info["size_mm"] == [200.0, 140.0] and info["page_mm"] == [220.0, 160.0]
    with Image.open(tmp_path / "b.png") as im:
        size, dpi = im.size, im.info["dpi"]
    assert abs(size[0] - 220 / 25.4 * 100) <= 1.5 and abs(size[1] - 160 / 25.4 * 100) <= 1.5
    assert abs(dpi[0] - 100) < 0.5
    pdf = (tmp_path / "b.pdf").read_bytes()
    assert pdf.startswith(b"%PDF")
    assert b"MediaBox [ 0 0 623.622047" in pdf and b" 453.543307" in pdf  # 220 x 160 mm in points


def test_undistort_command(tmp_path, mild_image_dir):
    import cv2

    from calib import write_calibration
    from poseflex_classic.camera import Camera

    cam = Camera.from_focal(260.0, 320, 240, dist=(-0.12, 0.05, 0, 0, 0))
    write_calibration(tmp_path / "cam.json", cam, format="json")
    base = ["undistort", str(mild_image_dir), "--camera", str(tmp_path / "cam.json"), "--out", str(tmp_path / "u")]
    rc = main([*base, "--alpha", "1", "--write-camera", str(tmp_path / "new.yaml"), "--no-progress"])
    assert rc == 0
    outs = sorted((tmp_path / "u").glob("*.png"))
    assert len(outs) == 10 and cv2.imread(str(outs[0])).shape[:2] == (240, 320)
    from calib import read_camera_file

    new = read_camera_file(tmp_path / "new.yaml")
    assert np.all(new.dist == 0) and new.fx < cam.fx  # alpha 1 keeps every source pixel
    assert main([*base, "--alpha", "2"]) == 2


def test_calibrate_writes_the_uncertainty_grid(mild_image_dir, tmp_path, capsys):
    csv = tmp_path / "u.csv"
    argv = ["calibrate", str(mild_image_dir), "--board", "chessboard:7x5:14", "--out"]
    argv += [str(tmp_path / "c.yaml"), "--no-progress", "--uncertainty", str(csv)]
    assert main([*argv, "--uncertainty-threshold", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "projection uncertainty (one sigma" in out and "next view: board centre at" in out
    assert "sigma > 0.05 px over" in out
    lines = csv.read_text().splitlines()
    assert lines[0] == "x,y,sigma_px" and len(lines) == 1 + 40 * 30
    xys = np.array([[float(t) for t in line.split(",")] for line in lines[1:]])
    assert xys[:, 0].min() == 0 and xys[:, 0].max() == 319 and xys[:, 1].max() == 239
    assert np.all(xys[:, 2] > 0) and np.all(np.isfinite(xys[:, 2]))
    assert "# uncertain_region: sigma > 0.05 px" in (tmp_path / "c.yaml").read_text()
    assert main([*argv[:-1], str(tmp_path / "v.csv"), "--uncertainty-grid", "20x10"]) == 2
    assert "--uncertainty-grid must be at least 40x30" in capsys.readouterr().err


def test_camera_diff_command(tmp_path, capsys):
    from calib import write_calibration
    from poseflex_classic.camera import Camera

    a = Camera.from_focal(260.0, 320, 240, dist=(-0.12, 0.05, 0, 0, 0))
    write_calibration(tmp_path / "a.yaml", a)
    write_calibration(tmp_path / "b.yaml", a.replace(K=a.K + np.array([[0, 0, 0.3], [0, 0, 0.4], [0, 0, 0]])))
    write_calibration(tmp_path / "small.yaml", Camera.from_focal(260.0, 160, 120))
    png = tmp_path / "d.png"
    rc = main(["camera", "diff", str(tmp_path / "a.yaml"), str(tmp_path / "b.yaml"), "--png", str(png)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "max 0.5000 px, p95 0.5000 px" in out and "camera frame held fixed" in out
    assert png.stat().st_size > 1000
    assert main(["camera", "diff", str(tmp_path / "a.yaml"), str(tmp_path / "small.yaml")]) == 2
    assert "image size 160x120 differs" in capsys.readouterr().err
