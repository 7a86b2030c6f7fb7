"""Real data from ../shared/data (README sections 8.1-8.3): OpenCV's own reference values."""

import numpy as np

import calib
from calib import Detection, calibrate


def _left(shared_data):
    d = shared_data("opencv_samples_chessboard_stereo")
    files = sorted(d.glob("left[0-9][0-9].jpg"))
    assert len(files) == 13
    return files


def test_left01_14_matches_opencv_reference_a(shared_data):
    board = calib.parse_board("chessboard:9x6:1")
    dets = calib.detect_sources(_left(shared_data), board, detector="classic", subpix_window=5)
    cal = calibrate(dets, board, model="opencv")
    assert cal.flags == 0
    assert abs(cal.rms_px - 0.196334638034) < 0.01
    K_ref = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
    d_ref = np.array([-0.281325576, 0.0291130406, 0.00121234330, -0.000140825372, 0.154865844])
    assert np.abs(cal.camera.K - K_ref).sum() < 10
    assert np.abs(cal.camera.dist - d_ref).sum() < 0.05


def test_left02_is_flagged_with_the_samples_11x11_window(shared_data):
    board = calib.parse_board("chessboard:9x6:25")
    dets = calib.detect_sources(_left(shared_data), board, detector="classic", subpix_window=11)
    cal = calibrate(dets, board)
    views = [o for o in cal.outliers if o.kind == "view"]
    assert [o.source.rsplit("/", 1)[-1] for o in views] == ["left02.jpg"]
    assert cal.worst_view.source.endswith("left02.jpg") and cal.worst_view.rms_px > 1.0
    dropped = calibrate(dets, board, drop_outliers=True)
    assert dropped.rms_px < 0.3 < cal.rms_px


def _calib1(shared_data):
    tok = (shared_data("opencv_extra_calib1") / "calib1.dat").read_text().split()
    pos = 0

    def take(n):
        nonlocal pos
        v = np.array(tok[pos : pos + n], float)
        pos += n
        return v

    w, h = take(2).astype(int)
    cols, rows = take(2).astype(int)
    n = int(take(1)[0])
    flags = int(take(1)[0])
    take(n * cols * rows * 3)  # object points: the 7x5 grid, 2.54 spacing
    img = take(n * cols * rows * 2).reshape(n, -1, 2)
    ref = take(8)
    take(9 * n)
    tvecs = take(3 * n).reshape(n, 3)
    std = take(60)
    board = calib.parse_board(f"chessboard:{cols}x{rows}:2.54")  # the file's unit is cm
    dets = [Detection(f"view{k}", True, (w, h), img[k], np.arange(cols * rows)) for k in range(n)]
    return board, dets, flags, ref, tvecs, std


def test_calib1_matches_the_matlab_toolbox(shared_data):
    board, dets, flags, ref, tvecs, std = _calib1(shared_data)
    cal = calibrate(dets, board, model="k1,k2,p1,p2")
    assert cal.flags == flags == 14464
    cam = cal.camera
    got = np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:4]])
    assert np.all(np.abs(got - ref) <= 0.1 * np.abs(ref))
    for v, t in zip(cal.views, tvecs, strict=True):
        assert np.all(np.abs(v.tvec - t) <= 0.1 * np.abs(t) + 1e-9)
    sig = np.array([cal.std[k] for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")])
    assert np.all(np.abs(sig - std[:8]) <= 0.5 * std[:8])
    # the only warning: the principal point's 6-9 px sigma (Bouguet's too) moves every ray
    assert len(cal.warnings) == 1 and "projection uncertainty" in cal.warnings[0]
    assert "over 100 % of the image" in cal.warnings[0]


def test_calib1_with_all_terms_free_warns_about_k3_and_auto_avoids_it(shared_data):
    board, dets, *_ = _calib1(shared_data)
    free = calibrate(dets, board, model="opencv")
    assert free.camera.dist[4] > 10  # k3 explodes (about 27.8)
    assert any("k3" in w for w in free.warnings)
    auto = calibrate(dets, board, model="auto", rng=0)
    assert "k3" not in auto.model
    assert not any("k3" in w for w in auto.warnings)


def test_charuco_tutorial_set_within_two_percent(shared_data):
    d = shared_data("opencv_aruco_charuco_tutorial")
    files = sorted(d.glob("charuco_calib_img_0*.jpg"))
    board = calib.parse_board("charuco:5x7:40:20:DICT_6X6_250")
    dets = calib.detect_sources(files, board)
    assert [x.detector for x in dets] == ["charuco"] * 4
    cal = calibrate(dets, board)
    cam = cal.camera
    assert abs(cam.fx / 452.51072 - 1) < 0.02 and abs(cam.fy / 456.76708 - 1) < 0.02
    assert abs(cam.cx - 317.70297) < 5 and abs(cam.cy - 277.75156) < 5
    assert cal.rms_px < 0.3
