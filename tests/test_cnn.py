"""The CNN+MLP baseline: the paper's layer sizes, shapes, a short training run, checkpoints, the
estimator and the missing-torch message."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.cnn.data import class_windows, find_crop, preprocess, render_training_set
from poseflex_classic.cnn.metrics import classification_report
from poseflex_classic.markers.robot import default_robot

torch = pytest.importorskip("torch")

from poseflex_classic.cnn.model import (  # noqa: E402
    PAPER_PARAM_COUNTS,
    layer_param_counts,
    make_classifier,
    make_regressor,
)


@pytest.fixture(scope="module", autouse=True)
def _two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(min(2, old))
    yield
    torch.set_num_threads(old)


def test_parameter_counts_match_the_paper():
    assert layer_param_counts(make_classifier(12)) == PAPER_PARAM_COUNTS["cnn"]
    assert layer_param_counts(make_regressor(12)) == PAPER_PARAM_COUNTS["mlp"]
    assert PAPER_PARAM_COUNTS["cnn"] == (448, 9280, 36928, 921664, 780)
    assert PAPER_PARAM_COUNTS["mlp"] == (78, 56, 9)


def test_forward_shapes():
    clf, reg = make_classifier(12, seed=0).eval(), make_regressor(12, seed=0).eval()
    x = torch.zeros(2, 3, 128, 128)
    assert clf.features(x).shape == (2, 14400)
    logits = clf(x)
    assert logits.shape == (2, 12)
    assert reg(torch.softmax(logits, 1)).shape == (2,)
    assert make_classifier(36)(x).shape == (2, 36)


def test_class_windows_cover_the_joint_ranges():
    r = default_robot()
    for step, n in ((20.0, 9), (15.0, 12), (10.0, 18), (5.0, 36)):
        ws = class_windows(r.q_min, r.q_max, step)
        assert [w.n_classes for w in ws] == [n] * 3
        for w, lo, hi in zip(ws, r.q_min, r.q_max, strict=True):
            assert w.lo <= lo + 1e-12 and w.lo + w.width >= hi - 1e-12
            assert np.isclose(w.step, np.deg2rad(step))


@pytest.fixture(scope="module")
def frames():
    """A few rendered frames of the paper's set-up, half without markers."""
    robot = default_robot(10.0, 700.0, known_base=True)
    images, q = render_training_set(robot, 16, rng=3)
    return robot, images, q


def test_crop_covers_the_arm(frames):
    robot, images, q = frames
    u0, v0, side = find_crop(images)
    W, H = robot.camera.size
    assert 0 <= u0 and u0 + side <= W and 0 <= v0 and v0 + side <= H
    assert side < H  # the arm is a small part of the frame
    # the projected end effector of every frame lies inside the crop
    from poseflex_classic.camera import project_points

    uv = project_points(robot.camera, robot.ee_position(q), robot.T_cam_base)
    assert np.all((uv[:, 0] > u0) & (uv[:, 0] < u0 + side) & (uv[:, 1] > v0) & (uv[:, 1] < v0 + side))
    x = preprocess(images[0], (u0, v0, side))
    assert x.shape == (128, 128, 3) and x.dtype == np.uint8
    assert np.array_equal(x[..., 0], x[..., 2])  # grey replicated to three channels


def test_short_training_reduces_the_loss(frames):
    from poseflex_classic.cnn.train import TrainConfig, train_cnn

    robot, images, q = frames
    cfg = TrainConfig(epochs=3, batch=4, mlp_epochs=30, seed=0)
    model, hist = train_cnn(images, q, robot, cfg)
    for losses in hist["cnn_loss"]:
        assert len(losses) == 3
        assert losses[-1] < losses[0]
    for losses in hist["mlp_loss"]:
        assert losses[-1] < losses[0]
    assert model.config["train"]["epochs"] == 3
    assert [w["n_classes"] for w in model.config["windows"]] == [12, 12, 12]


@pytest.fixture(scope="module")
def tiny_model(frames):
    from poseflex_classic.cnn.train import TrainConfig, train_cnn

    robot, images, q = frames
    model, _ = train_cnn(images, q, robot, TrainConfig(epochs=1, mlp_epochs=2, seed=1))
    return model


def test_save_load_round_trip(tiny_model, frames, tmp_path):
    from poseflex_classic.cnn.train import CNNModel

    _, images, _ = frames
    path = tiny_model.save(tmp_path / "w.pt")
    loaded = CNNModel.load(path)
    assert loaded.config == tiny_model.config
    assert loaded.crop == tiny_model.crop
    a, b = tiny_model.predict(images[:4]), loaded.predict(images[:4])
    assert np.allclose(a["q"], b["q"], atol=1e-6)
    assert np.array_equal(a["cls"], b["cls"])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"bad\.pt"):
        CNNModel.load(tmp_path / "bad.pt")


def test_mlp_learns_angles_from_class_probabilities():
    """From soft one-hot class probabilities the MLP recovers the angle to within a bin."""
    from poseflex_classic.cnn.train import _fit

    w = class_windows([-np.pi / 2], [np.pi / 2], 15.0)[0]
    rng = np.random.default_rng(0)
    q = rng.uniform(w.lo, w.lo + w.width, 800)
    k = w.classify(q)
    P = np.full((q.size, 12), 0.02)
    P[np.arange(q.size), k] = 1 - 0.02 * 11
    reg = make_regressor(12, seed=0)
    Pt = torch.from_numpy(P.astype(np.float32))
    target = torch.from_numpy(w.normalise(q).astype(np.float32))
    gen = torch.Generator().manual_seed(0)
    _fit(
        torch,
        reg,
        Pt,
        target,
        torch.nn.functional.mse_loss,
        lr=0.01,
        momentum=0.9,
        batch=16,
        epochs=60,
        gen=gen,
        progress=False,
        desc="",
    )
    with torch.no_grad():
        q_hat = w.denormalise(reg(Pt).numpy())
    err = np.abs(q_hat - w.centres()[k])
    assert np.median(err) < np.deg2rad(3.0)
    assert np.max(np.abs(q_hat - q)) < np.deg2rad(15.0)


def test_input_standardisation_ignores_brightness_and_contrast():
    from poseflex_classic.cnn.train import _to_tensor

    rng = np.random.default_rng(0)
    X = rng.integers(60, 140, (2, 128, 128, 3)).astype(np.uint8)
    a = _to_tensor(torch, X, "image")
    b = _to_tensor(torch, (X.astype(np.int64) * 3 // 2 + 20).astype(np.uint8), "image")
    assert torch.allclose(a.mean(dim=(1, 2, 3)), torch.zeros(2), atol=1e-5)
    assert torch.allclose(a.std(dim=(1, 2, 3)), torch.ones(2), atol=1e-4)
    assert torch.allclose(a, b, atol=0.02)  # up to the rounding of the scaled grey levels
    assert torch.isfinite(_to_tensor(torch, np.zeros((1, 128, 128, 3), np.uint8), "image")).all()


def test_mlp_trains_on_frames_the_cnn_did_not_see(frames):
    from poseflex_classic.cnn.train import TrainConfig, train_cnn

    robot, images, q = frames
    model, _ = train_cnn(images, q, robot, TrainConfig(epochs=1, mlp_epochs=2, mlp_holdout=0.25, seed=0))
    assert (model.config["images_cnn"], model.config["images_mlp"]) == (12, 4)
    assert model.input_norm == "image"
    with pytest.raises(ValueError, match="mlp_holdout"):
        TrainConfig(mlp_holdout=1.0)
    with pytest.raises(ValueError, match="optimizer"):
        TrainConfig(optimizer="rmsprop")


def test_classification_report_per_class():
    r = classification_report([0, 1, 1, 2, 2, 2], [0, 1, 2, 2, 2, 1], 4)
    assert r["accuracy"] == pytest.approx(4 / 6)
    assert r["precision"][:3] == pytest.approx([1.0, 0.5, 2 / 3])
    assert r["recall"][:3] == pytest.approx([1.0, 0.5, 2 / 3])
    assert r["support"].tolist() == [1, 2, 3, 0]
    assert np.isnan(r["precision"][3]) and np.isnan(r["f1"][3])


def test_cnn_estimator_writes_spec_rows(tiny_model, frames):
    from poseflex_classic.cnn.estimator import CNNEstimator
    from poseflex_classic.markers.estimator import MarkerFrame

    robot, images, _ = frames
    est = CNNEstimator(robot, weights=tiny_model, batch=3, refine="edges")
    seq = [
        MarkerFrame("a", images[0]),
        MarkerFrame("b", error="unreadable-image"),
        MarkerFrame("c", images[1][:100]),
        *[MarkerFrame(str(k), im) for k, im in enumerate(images[2:6])],
    ]
    res = list(est.estimate_sequence(seq))
    assert [r.status for r in res[:3]] == ["ok", "unreadable-image", "image-size 1280x100 != 1280x960"]
    assert all(r.ok for r in res[3:]) and len(res) == 7
    for r in (res[0], *res[3:]):
        assert np.all(r.q >= robot.q_min) and np.all(r.q <= robot.q_max)
        assert np.allclose(r.ee, robot.ee_position(r.q))
    single = est.estimate(MarkerFrame("a", images[0]))
    assert np.allclose(single.q, res[0].q, atol=1e-6)


def test_cli_train_estimate(tmp_path, capsys, monkeypatch):
    from poseflex_classic.cli import main

    data = tmp_path / "d"
    assert (
        main(
            [
                "simulate",
                "markers",
                "--out",
                str(data),
                "--n",
                "8",
                "--seed",
                "4",
                "--markers-fraction",
                "0.5",
                "--no-progress",
            ]
        )
        == 0
    )
    w = tmp_path / "w.pt"
    assert (
        main(
            [
                "train",
                "cnn",
                "--data",
                str(data),
                "--out",
                str(w),
                "--epochs",
                "1",
                "--mlp-epochs",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    out = tmp_path / "est.csv"
    assert (
        main(
            [
                "estimate",
                "markers",
                str(data),
                "--method",
                "cnn",
                "--weights",
                str(w),
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    lines = out.read_text().splitlines()
    assert lines[0] == "frame,q_1,q_2,q_3,ee_x,ee_y,ee_z,markers,status"
    assert len(lines) == 9 and all(line.endswith(",0,ok") for line in lines[1:])
    # without --weights: the shipped weights
    d = tmp_path / "d.csv"
    assert main(["estimate", "markers", str(data), "--method", "cnn", "--out", str(d), "--no-progress"]) == 0
    shipped = d.read_text().splitlines()
    assert len(shipped) == 9 and all(line.endswith(",0,ok") for line in shipped[1:]) and shipped != lines
    # poseflex bench --weights hands the file to the cnn section
    import poseflex_classic.cnn.bench as cnn_bench

    seen = {}
    monkeypatch.setattr(cnn_bench, "cnn_section", lambda **kw: seen.update(kw) or "cnn")
    assert main(["bench", "--only", "cnn", "--weights", str(w), "--no-progress"]) == 0
    assert seen["weights"] == str(w)
    capsys.readouterr()
    assert main(["bench", "--only", "cnn", "--weights", str(tmp_path / "none.pt")]) == 2
    assert main(["bench", "--only", "markers", "--weights", str(w)]) == 2
    assert "--weights" in capsys.readouterr().err
    # the MLPs refitted on the same frames, the CNNs kept, the file a quarter of the size
    w2 = tmp_path / "w2.pt"
    argv = ["train", "cnn", "--data", str(data), "--out", str(w2), "--refit-mlp", str(w)]
    assert main([*argv, "--mlp-epochs", "3", "--storage", "int8", "--no-progress"]) == 0
    from poseflex_classic.cnn.train import CNNModel

    a, b = CNNModel.load(w), CNNModel.load(w2)
    assert b.config["train"]["mlp_epochs"] == 3 and b.config["cnn_from"]["train"]["mlp_epochs"] == 2
    assert w2.stat().st_size < 0.3 * w.stat().st_size
    wa, wb = a.classifiers[0].head[0].weight.detach(), b.classifiers[0].head[0].weight.detach()
    assert torch.allclose(wa, wb, atol=float(wa.abs().max()) / 254 + 1e-7)
    capsys.readouterr()
    assert main([*argv, "--step-deg", "10"]) == 2
    assert "--step-deg" in capsys.readouterr().err


def test_missing_torch_is_one_line_exit_2(monkeypatch, tmp_path, capsys):
    import builtins

    from poseflex_classic.cli import main

    real_import = builtins.__import__

    def no_torch(name, *args, **kwargs):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_torch)
    code = main(["train", "cnn", "--data", str(tmp_path), "--out", str(tmp_path / "w.pt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "pip install 'poseflex-classic[torch]'" in err[0]
    from poseflex_classic.cnn.bench import cnn_section

    text = cnn_section(quick=True, progress=False).splitlines()
    assert len(text) == 2 and "skipped" in text[1] and "torch" in text[1]


def test_augment_batch_perturbs_each_image_within_its_ranges():
    from poseflex_classic.cnn.train import augment_batch

    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(60, 180, (8, 3, 32, 32)).astype(np.float32))
    g = torch.Generator().manual_seed(0)
    y = augment_batch(x, generator=g)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 255
    # reproducible from the generator, different per image
    assert torch.equal(y, augment_batch(x, generator=torch.Generator().manual_seed(0)))
    d = (y - x).mean(dim=(1, 2, 3))
    assert float(d.abs().max()) <= 20 + 3  # the brightness range, plus the shift's and blur's change of mean
    assert len(set(np.round(d.numpy(), 3))) == 8
    # with every range closed it is the identity
    off = {"brightness": 0.0, "contrast": (1.0, 1.0), "noise": (0.0, 0.0), "blur_p": 0.0, "shift": 0}
    assert torch.allclose(augment_batch(x, generator=g, ranges=off), x, atol=1e-4)
    # a shift alone moves a bright square by at most 4 px and keeps it whole
    sq = torch.zeros(1, 3, 32, 32)
    sq[..., 12:20, 12:20] = 200.0
    s = augment_batch(sq, generator=torch.Generator().manual_seed(3), ranges={**off, "shift": 4})
    rows, cols = torch.nonzero(s[0, 0] > 100, as_tuple=True)
    assert len(rows) == 64 and abs(int(rows.min()) - 12) <= 4 and abs(int(cols.min()) - 12) <= 4
    # blur alone spreads the square's edge
    b = augment_batch(sq, generator=g, ranges={**off, "blur_p": 1.0, "blur_sigma": (1.0, 1.0)})
    assert 0 < float(b[0, 0, 16, 11]) < 100 and float(b[0, 0, 16, 16]) > 150


def test_augmented_training_records_its_ranges(frames):
    from poseflex_classic.cnn.train import AUGMENT, TrainConfig, train_cnn

    robot, images, q = frames
    model, hist = train_cnn(images, q, robot, TrainConfig(epochs=2, batch=4, mlp_epochs=2, augment=True, seed=0))
    assert model.config["train"]["augment"] is True and model.config["augment_ranges"] == AUGMENT
    assert all(np.isfinite(h).all() for h in hist["cnn_loss"])


def test_int8_and_float16_storage_keep_the_predictions(tiny_model, frames, tmp_path):
    from poseflex_classic.cnn.train import CNNModel

    _, images, _ = frames
    ref = tiny_model.predict(images[:6])
    sizes = {}
    for storage in ("float32", "float16", "int8"):
        path = tiny_model.save(tmp_path / f"{storage}.pt", storage=storage)
        sizes[storage] = path.stat().st_size
        got = CNNModel.load(path).predict(images[:6])
        assert np.abs(got["q"] - ref["q"]).max() < np.deg2rad(0.5), storage
    assert sizes["int8"] < 0.3 * sizes["float32"] and sizes["float16"] < 0.55 * sizes["float32"]
    with pytest.raises(ValueError, match="storage"):
        tiny_model.save(tmp_path / "x.pt", storage="int4")


def test_shipped_weights_load_and_predict_rendered_frames():
    """The weights in the package: read with weights_only, and close on frames they never saw."""
    from poseflex_classic.cnn.estimator import CNNEstimator, shipped_weights
    from poseflex_classic.markers.dataset import trajectory
    from poseflex_classic.markers.estimator import MarkerFrame
    from poseflex_classic.markers.render import MarkerRenderer

    path = shipped_weights()
    assert path.stat().st_size < 5e6  # small enough for the wheel
    robot = default_robot(10.0, 700.0, known_base=True)
    renderer = MarkerRenderer(robot)
    est = CNNEstimator(robot.replace(T_cam_base=None))
    assert est.model.config["train"]["augment"] is True and est.model.config["train"]["epochs"] == 100
    rng = np.random.default_rng(12345)
    for j, exp in enumerate(("j1", "j2", "j3")):  # the paper's protocol: joint j swept, the others held
        q = np.clip(trajectory(exp, 6, rng=rng), robot.q_min, robot.q_max)
        frames = [MarkerFrame(str(k), renderer.render(qk, rng=rng, markers=k % 2 == 0)) for k, qk in enumerate(q)]
        res = list(est.estimate_sequence(frames))
        assert all(r.ok and r.markers == 0 for r in res)
        err = np.rad2deg(np.abs(np.array([r.q for r in res]) - q))
        # docs/cnn_bench.txt: 2.3 / 2.4 / 2.0 deg on 40 frames; a constant guess is off by ~20 here
        assert err[:, j].mean() < 8.0, (exp, err)
        assert err.max() < 25.0, (exp, err)


def test_bench_run_tables_and_figure_on_the_same_frames(tmp_path):
    from poseflex_classic.cnn.bench import format_cnn_bench, plot_protocol, protocol_errors, run_cnn_bench

    run = run_cnn_bench(n=2, seed=1, progress=False, methods=("chain fit", "CNN+MLP"))
    assert set(run["data"]) == {"j1", "j2", "j3", "random"} and run["model"] is not None
    errs = protocol_errors(run)
    assert set(errs) == {"chain fit", "CNN+MLP"}
    assert list(errs["CNN+MLP"])[:3] == ["q_1 (j1)", "q_2 (j2)", "q_3 (j3)"]
    # the errors are those of the tables: joint j's MAE in experiment j
    m = run["results"]["j2"]["CNN+MLP"][0]["joints"][1]["mae_deg"]
    assert np.isclose(np.nanmean(errs["CNN+MLP"]["q_2 (j2)"]), m)
    text = format_cnn_bench(run)
    assert "the paper's protocol" in text and "classifier q_3" in text and "per-marker" not in text
    plot_protocol(run, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 10_000
    # without the CNN+MLP no model is loaded
    run = run_cnn_bench(n=1, progress=False, methods=("chain fit",))
    assert run["model"] is None and "classifier" not in format_cnn_bench(run)
