import numpy as np
import pytest

from poseflex_classic.flex.io.dataset import FlexDataset, read_pose_csv
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.model.shape_prior import farthest_point_sampling, shape_prior, tube_surface
from poseflex_classic.flex.sim.corrupt import CORRUPTIONS, corrupt_frame, parse_corruptions, vary_arm
from poseflex_classic.flex.sim.render import render_frame
from poseflex_classic.flex.sim.simulate import YAW_RANGE, sample_poses, write_dataset

SCENE = default_scene()


def test_groups_vary_what_they_should():
    g1 = sample_poses("G1", 200, rng=1)
    g2 = sample_poses("G2", 200, rng=1)
    g3 = sample_poses("G3", 200, rng=1)
    assert np.ptp(g1[:, :3], axis=0).max() == 0 and np.ptp(g1[:, 3]) > 5
    assert np.ptp(g2[:, :2], axis=0).max() == 0 and np.abs(g2[:, 2]).max() <= YAW_RANGE and np.ptp(g2[:, 2]) > 0.4
    assert np.ptp(g3, axis=0).min() > 0.5
    for g in (g1, g2, g3):
        assert np.all(g[:, 0] >= 0) and np.all(np.abs(g[:, 3]) <= np.pi)
    with pytest.raises(ValueError, match="group"):
        sample_poses("G4", 2)


def test_same_seed_same_bytes(tmp_path):
    a = write_dataset(tmp_path / "a", n=2, seed=3, corrupt="mask-noise")
    b = write_dataset(tmp_path / "b", n=2, seed=3, corrupt="mask-noise")
    c = write_dataset(tmp_path / "c", n=2, seed=4, corrupt="mask-noise")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert {"poses.csv", "scene.yaml", "camera.yaml"} <= {str(f) for f in files}
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert (a / "masks" / "00000.png").read_bytes() != (c / "masks" / "00000.png").read_bytes()
    ds = FlexDataset(a)
    assert ds.frames == ["00000", "00001"]
    truth = read_pose_csv(a / "poses.csv")
    assert truth.q.shape == (2, 4) and truth.status == ["ok", "ok"]
    assert not np.array_equal(ds.clean_mask("00000"), ds.frame("00000").mask)  # corrupted vs clean


@pytest.mark.parametrize("kind", CORRUPTIONS)
def test_each_corruption_changes_the_frame(kind):
    f = render_frame(SCENE, [0.6, 0.45, 0.1, 1.0], rng=0)
    img, mask = corrupt_frame(f, [(kind, 0.8)], rng=1, camera=SCENE.camera)
    assert img.shape == f.image.shape and mask.shape == f.mask.shape
    changed_img = np.abs(img.astype(int) - f.image).mean() > 1.0
    changed_mask = (mask != f.mask).sum() > 20
    assert changed_img or changed_mask
    if kind in ("occlusion", "mask-noise"):
        assert changed_mask
        iou = (mask & f.mask).sum() / (mask | f.mask).sum()
        assert 0.3 < iou < 1.0  # corrupted, but still the arm


def test_parse_corruptions_errors():
    assert parse_corruptions("dark:0.2,blur") == [("dark", 0.2), ("blur", 0.5)]
    with pytest.raises(ValueError, match="unknown corruption"):
        parse_corruptions("fog")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        parse_corruptions("blur:2")


def test_arm_variants():
    arm = SCENE.arm
    assert vary_arm(arm, "thin").radius == pytest.approx(1.6)
    assert vary_arm(arm, "long").length == pytest.approx(1.2 * arm.length)
    three = vary_arm(arm, "three-segment")
    assert three.n_segments == 3
    q = sample_poses("G3", 3, n_segments=3, rng=0)
    assert q.shape == (3, 5)
    mask = render_frame(SCENE.replace(arm=three), q[0], rng=0).mask
    assert mask.sum() > 1000


def test_shape_prior_labels_and_radius():
    from poseflex_classic.flex.model.arm import arm_frames

    q = [0.8, -0.4, 0.2, 1.0]
    pts, labels, ctrl = shape_prior(SCENE.arm, q, n_control=6, n_cyl=50, rng=0)
    assert set(labels.tolist()) == {0, 1, 2, 3}
    assert len(ctrl) == 5 + 12  # the 5 ends of the 4 parts + 6 random points per segment
    # every point lies about r from the backbone
    s = np.linspace(0, SCENE.arm.length, 3000)
    bb, _ = arm_frames(SCENE.arm, q, s)
    d = np.min(np.linalg.norm(pts[:, None, :] - bb[None, ::5, :], axis=2), axis=1)
    # cylinders on chords of the arcs: off by at most the sagitta c^2 kappa / 8 of the longest chord
    assert np.all(d < SCENE.arm.radius + 18.0**2 * (0.8 / 18.0) / 8) and abs(np.median(d) - SCENE.arm.radius) < 0.1
    idx = farthest_point_sampling(pts, 32)
    assert len(set(idx.tolist())) == 32
    spread = np.linalg.norm(pts[idx][:, None] - pts[idx][None], axis=2)
    np.fill_diagonal(spread, np.inf)
    rand = pts[np.random.default_rng(0).choice(len(pts), 32, replace=False)]
    rs = np.linalg.norm(rand[:, None] - rand[None], axis=2)
    np.fill_diagonal(rs, np.inf)
    assert spread.min() > rs.min()  # FPS spreads centres out


def test_shear_prior_is_longer():
    _a, _, ca = shape_prior(SCENE.arm, [0.0, 0.0, 0.4, 0.0], n_control=0, rng=0)
    _b, _, cb = shape_prior(SCENE.arm, [0.0, 0.0, 0.4, 0.0], n_control=0, rng=0, yaw_model="shear")
    assert np.linalg.norm(cb[-1]) > np.linalg.norm(ca[-1]) * 1.05


def test_tube_surface_is_closed_at_both_ends():
    pts, nrm = tube_surface(SCENE.arm, [0.0, 0.0, 0.0, 0.0])
    assert np.any(np.all(np.isclose(nrm, [-1, 0, 0]), axis=1)) and np.any(np.all(np.isclose(nrm, [1, 0, 0]), axis=1))
    radial = np.hypot(pts[:, 1], pts[:, 2])
    assert radial.max() == pytest.approx(SCENE.arm.radius)
