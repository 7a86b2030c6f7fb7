import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from poseflex_classic.cli import build_parser, main
from poseflex_classic.flex.io.dataset import read_pose_csv


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_every_command_has_help(capsys):
    parser = build_parser()
    top = next(a for a in parser._actions if a.dest == "command")
    for name, sub in top.choices.items():
        with pytest.raises(SystemExit) as info:
            main([name, "--help"])
        assert info.value.code == 0, name
        kinds = [a for a in sub._actions if a.dest == "kind"]
        for kind in kinds[0].choices if kinds else []:
            with pytest.raises(SystemExit) as info:
                main([name, kind, "--help"])
            assert info.value.code == 0, (name, kind)
    capsys.readouterr()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "ds"
    assert main(["simulate", "flex", "--out", str(out), "--n", "3", "--group", "G2", "--seed", "2", "--no-progress"]) == 0
    return out


def test_simulate_estimate_evaluate(dataset, tmp_path, capsys):
    pred = tmp_path / "pred.csv"
    code, _, _ = _run(capsys, "estimate", "flex", str(dataset), "--method", "skeleton", "--out", str(pred), "--no-progress")
    assert code == 0
    table = read_pose_csv(pred)
    assert table.frames == ["00000", "00001", "00002"]
    header = pred.read_text().splitlines()[0].split(",")
    assert header == ["frame", "bend_1", "bend_2", "yaw", "roll", "bend_1_std", "bend_2_std", "yaw_std", "roll_std", "cost", "status"]
    meta = json.loads((tmp_path / "pred.csv.meta.json").read_text())
    assert meta["method"] == "skeleton" and "poseflex estimate flex" in meta["command"]
    js = tmp_path / "m.json"
    code, out, _ = _run(capsys, "evaluate", "flex", "--truth", str(dataset / "poses.csv"), "--pred", str(pred), "--json", str(js))
    assert code == 0 and "Acc5" in out and "delta" in out
    assert len(json.loads(js.read_text())["parameters"]) == 4


def test_estimate_to_stdout(dataset, capsys):
    code, out, _ = _run(capsys, "estimate", "flex", str(dataset), "--no-progress")
    assert code == 0 and out.startswith("frame,bend_1") and len(out.strip().splitlines()) == 4


def test_bad_frames_become_failed_rows(dataset, tmp_path, capsys):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    cv2.imwrite(str(ds / "masks" / "00001.png"), np.full((10, 10), 255, np.uint8))  # wrong size
    m = cv2.imread(str(ds / "masks" / "00002.png"), cv2.IMREAD_GRAYSCALE)
    m[0, 0] = 7
    cv2.imwrite(str(ds / "masks" / "00002.png"), m)  # not binary
    (ds / "masks" / "00003.png").write_bytes(b"not a png")  # unreadable
    (ds / "images" / "00003.png").write_bytes(b"not a png")
    code, out, _ = _run(capsys, "estimate", "flex", str(ds), "--no-progress")
    assert code == 0
    rows = [r.split(",") for r in out.strip().splitlines()[1:]]
    assert [r[0] for r in rows] == ["00000", "00001", "00002", "00003"]
    status = [r[-1] for r in rows]
    assert status[0] == "ok" or not status[0].startswith("bad-frame")
    assert "camera is 640x480" in status[1] and "not binary" in status[2] and "cannot read" in status[3]
    assert all(r[1] == "" for r in rows[1:])


@pytest.mark.parametrize(
    "argv, word",
    [
        (["estimate", "flex", "/nonexistent/ds"], "/nonexistent/ds"),
        (["evaluate", "flex", "--truth", "/nonexistent/t.csv", "--pred", "/nonexistent/p.csv"], "t.csv"),
        (["simulate", "flex", "--out", "/tmp/x", "--corrupt", "fog"], "fog"),
        (["simulate", "flex", "--out", "/tmp/x", "--n", "0"], "--n"),
    ],
)
def test_bad_usage_is_one_line_and_exit_2(argv, word, capsys):
    code, _, err = _run(capsys, *argv)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and word in err


def test_unknown_method_and_bad_scene(dataset, tmp_path, capsys):
    code, _, err = _run(capsys, "estimate", "flex", str(dataset), "--method", "nope")
    assert code == 2 and "unknown flex method 'nope'" in err
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    text = (ds / "scene.yaml").read_text().replace("  radius: 2.0\n", "")
    (ds / "scene.yaml").write_text(text)
    code, _, err = _run(capsys, "estimate", "flex", str(ds))
    assert code == 2 and "scene.yaml" in err and "arm.radius" in err


def test_console_entry_point_runs():
    r = subprocess.run([sys.executable, "-m", "poseflex_classic", "--version"], capture_output=True, text=True, check=False)
    assert r.returncode == 0 and "poseflex-classic" in r.stdout


def test_parsing_arguments_imports_nothing_heavy():
    code = "import sys; from poseflex_classic.cli import build_parser; build_parser(); print(sorted(m for m in ('cv2', 'numpy', 'scipy', 'casadi', 'torch') if m in sys.modules))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_an_option_the_method_lacks_is_exit_2_naming_it(dataset, capsys):
    code, out, err = _run(capsys, "estimate", "flex", str(dataset), "--method", "fit", "--option", "n_start=3")
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "'n_start'" in err and "n_starts" in err  # names the known ones


def test_options_reach_the_estimator_and_the_meta_file(dataset, tmp_path, capsys):
    pred = tmp_path / "p.csv"
    argv = ["estimate", "flex", str(dataset), "--method", "skeleton", "--option", "degree=4", "--out", str(pred)]
    code, _, _ = _run(capsys, *argv, "--no-progress")
    assert code == 0
    assert json.loads((tmp_path / "p.csv.meta.json").read_text())["degree"] == 4
    code, _, err = _run(capsys, "estimate", "flex", str(dataset), "--option", "degree")
    assert code == 2 and "KEY=VALUE" in err


def test_smooth_with_a_method_that_cannot_smooth_is_exit_2(dataset, capsys):
    code, _, err = _run(capsys, "estimate", "flex", str(dataset), "--method", "skeleton", "--smooth")
    assert code == 2 and "--smooth" in err and "skeleton" in err


def test_an_internal_error_is_one_line_exit_1_and_debug_shows_it(dataset, monkeypatch, capsys):
    from poseflex_classic.flex.eval import pipeline

    def broken(*args, **kwargs):
        raise KeyError("a bug deep inside")

    monkeypatch.setattr(pipeline, "estimate_dataset", broken)
    code, _, err = _run(capsys, "estimate", "flex", str(dataset))
    assert code == 1
    assert len(err.strip().splitlines()) == 1 and "internal error" in err and "a bug deep inside" in err
    with pytest.raises(KeyError):
        main(["--debug", "estimate", "flex", str(dataset)])
    # a ValueError from deep inside is a bug too, not bad usage
    monkeypatch.setattr(pipeline, "estimate_dataset", lambda *a, **k: float("x"))
    code, _, err = _run(capsys, "estimate", "flex", str(dataset))
    assert code == 1 and "ValueError" in err
