"""Random scenes: ranges, determinism, the lens and the view, the dataset they write."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.camera import Camera
from poseflex_classic.flex.model.scene import default_scene, read_scene
from poseflex_classic.flex.sim.random_scene import (
    RANGES,
    arm_in_view,
    lens_monotonic_over_image,
    random_scene,
    visible_share,
)
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.sim.simulate import sample_poses

SEEDS = range(40)


@pytest.fixture(scope="module")
def scenes():
    return [random_scene(s) for s in SEEDS]


def within(x, lo_hi):
    lo, hi = lo_hi
    return lo <= x <= hi


def test_ranges_over_many_seeds(scenes):
    for s in scenes:
        a, c = s.arm, s.camera
        assert a.n_segments in (2, 3)
        assert within(a.proximal_length, RANGES["proximal_length"])
        assert within(a.tip_length, RANGES["tip_length"])
        assert within(a.radius, RANGES["radius"])
        assert all(within(x, RANGES["segment_length"]) for x in a.segment_lengths)
        assert a.bend_limit == pytest.approx(0.6 * np.pi) and a.yaw_limit == pytest.approx(0.5 * np.pi)
        assert within(c.fx, RANGES["focal_px"]) and c.fx == c.fy
        assert 640 <= c.width <= 800 and c.height * 4 == c.width * 3
        assert abs(c.cx - (c.width - 1) / 2) <= 10 and abs(c.cy - (c.height - 1) / 2) <= 10
        assert within(c.dist[0], RANGES["k1"]) and within(c.dist[1], RANGES["k2"])
        t = s.T_cam_robot[:3, 3]
        assert within(np.linalg.norm(t), RANGES["root_distance_mm"])
        assert within(t[2], RANGES["root_ahead_mm"])
        tilt = np.degrees(np.arccos(s.T_cam_robot[2, 0]))  # root tangent +x_r against the optical axis
        assert tilt <= RANGES["tilt_deg"] + 1e-9
    # the draws do vary: both segment counts, barrel and pincushion lenses, several sizes
    assert {s.arm.n_segments for s in scenes} == {2, 3}
    assert min(s.camera.dist[0] for s in scenes) < -0.2 and max(s.camera.dist[0] for s in scenes) > 0
    assert len({s.camera.width for s in scenes}) > 3


def test_same_seed_same_scene(tmp_path):
    a, b = random_scene(11), random_scene(11)
    assert np.array_equal(a.T_cam_robot, b.T_cam_robot) and a.camera == b.camera and a.arm == b.arm
    c = random_scene(12)
    assert not np.array_equal(a.T_cam_robot, c.T_cam_robot)
    assert random_scene(np.random.default_rng(11)).arm == a.arm


def test_lens_monotonic_over_the_image(scenes):
    for s in scenes:
        c = s.camera
        assert lens_monotonic_over_image(c)
        # the distorted radius grows out to beyond the far corner
        corner = np.hypot(max(c.cx, c.width - c.cx) / c.fx, max(c.cy, c.height - c.cy) / c.fy)
        k1, k2 = c.dist[:2]
        r = np.linspace(0, 3, 3000)
        rd = r * (1 + k1 * r**2 + k2 * r**4)
        reach = np.nonzero(rd >= corner)[0]
        assert reach.size and np.all(np.diff(rd[: reach[0] + 1]) > 0)


def test_lens_check_rejects_a_fold():
    assert not lens_monotonic_over_image(Camera.from_focal(250.0, 800, 600, dist=(-0.35, 0.0, 0, 0, 0)))
    assert lens_monotonic_over_image(Camera.from_focal(250.0, 800, 600, dist=(-0.35, 0.08, 0, 0, 0)))


def test_arm_in_view(scenes):
    for s in scenes[:12]:
        assert arm_in_view(s)
        q = sample_poses("G3", 3, s.arm.n_segments, rng=0)
        for m in (render_mask(s, p, supersample=1) for p in q):
            assert m.shape == s.camera.shape
        assert np.mean([render_mask(s, p, supersample=1).sum() > 100 for p in q]) >= 2 / 3
    # a camera turned away from the arm sees nothing
    s = default_scene()
    T = s.T_cam_robot.copy()
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0]) @ T[:3, :3]
    away = s.replace(T_cam_robot=T)
    assert visible_share(away, np.zeros((1, 4)))[0] == 0.0 and not arm_in_view(away)


def test_group_poses_within_the_limits(scenes):
    for s in scenes[:10]:
        for g in ("G1", "G2", "G3"):
            q = sample_poses(g, 50, s.arm.n_segments, rng=1)
            assert np.all(np.abs(q[:, :-2]) <= s.arm.bend_limit)
            assert np.all(np.abs(q[:, -2]) <= s.arm.yaw_limit)


def test_bad_n_segments():
    with pytest.raises(ValueError, match="n_segments"):
        random_scene(0, n_segments=4)
    assert random_scene(0, n_segments=3).arm.n_segments == 3


def test_cli_writes_a_dataset_that_reads_back(tmp_path):
    from poseflex_classic.cli import main
    from poseflex_classic.flex.io.dataset import read_pose_csv

    out = tmp_path / "ds"
    assert main(["simulate", "flex", "--random-scene", "3", "--n", "2", "--out", str(out), "--no-progress"]) == 0
    scene, ref = read_scene(out), random_scene(3)
    assert scene.camera.size == ref.camera.size and scene.arm == ref.arm
    assert np.allclose(scene.T_cam_robot, ref.T_cam_robot, atol=1e-12)
    assert np.allclose(scene.camera.K, ref.camera.K) and np.allclose(scene.camera.dist, ref.camera.dist)
    assert sorted(p.name for p in (out / "masks").iterdir()) == ["00000.png", "00001.png"]
    table = read_pose_csv(out / "poses.csv")
    assert table.frames == ["00000", "00001"] and table.q.shape == (2, ref.arm.n_segments + 2)
    assert main(["simulate", "flex", "--random-scene", "3", "--scene", "x.yaml", "--out", str(out)]) == 2
