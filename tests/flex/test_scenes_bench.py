"""The observability test and the random-scene benchmark (``poseflex bench --scenes K``)."""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

import numpy as np
import pytest

from poseflex_classic import estimators
from poseflex_classic.flex.base import FlexEstimator, FlexResult
from poseflex_classic.flex.eval import scenes as scenes_mod
from poseflex_classic.flex.eval.observability import determined_parameters, mask_xor
from poseflex_classic.flex.model.arm import PCCPose
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.random_scene import random_scene
from poseflex_classic.flex.sim.render import render_mask, render_mask_coarse
from poseflex_classic.flex.sim.simulate import simulate_frames

# ---------------------------------------------------------------- observability


def test_mask_xor():
    a = np.zeros((4, 5), bool)
    b = a.copy()
    b[1, 2] = b[3, 4] = True
    assert mask_xor(a, b) == 2 and mask_xor(b, b) == 0
    with pytest.raises(ValueError, match="same shape"):
        mask_xor(a, b[:3])


def test_determined_on_a_bent_and_a_straight_arm():
    scene = default_scene()
    det = determined_parameters(scene, [[0.7, 0.4, 0.1, 1.0], [0.0, 0.0, 0.0, 1.0]])
    assert det[0].all()  # a bent arm in plain view shows everything
    assert det[1, :3].all() and not det[1, 3]  # straight: the roll moves nothing


def test_determined_matches_a_direct_render():
    scene = default_scene()
    q = np.array([0.5, -0.3, 0.05, 2.0])  # beta hidden behind the proximal segment: no pixel moves
    assert determined_parameters(scene, q).tolist() == [[True, False, True, True]]
    m0 = render_mask_coarse(scene, q)
    for j in range(4):
        changes = []
        for d in (-5.0, 5.0):
            p = q.copy()
            p[j] += np.radians(d)
            changes.append(np.count_nonzero(render_mask_coarse(scene, p) != m0))
        kw = {"boundary_frac": 0.0, "params": [j], "render": render_mask_coarse}
        for tol in (max(min(changes) - 1, 0), max(changes)):
            det = determined_parameters(scene, q, tol_px=tol, **kw)[0]
            assert det[j] == (min(changes) > tol)
            assert not np.delete(det, j).any()  # untested columns stay False
        either = determined_parameters(scene, q, tol_px=min(changes), require="either", **kw)[0, j]
        assert either == (max(changes) > min(changes))


def test_moves_stay_within_the_limits():
    scene = default_scene()
    lim = scene.arm.bend_limit
    seen = []

    def spy(sc, pose):
        seen.append(np.array(pose, dtype=float))
        return render_mask(sc, pose, supersample=1)

    determined_parameters(scene, [[lim, 0.2, scene.arm.yaw_limit, 0.3]], render=spy)
    seen = np.array(seen)
    assert np.all(np.abs(seen[:, :2]) <= lim + 1e-12) and np.all(np.abs(seen[:, 2]) <= scene.arm.yaw_limit + 1e-12)
    # at the limit only the inward move is tried: 1 + (1 + 2 + 1 + 2) renders
    assert len(seen) == 7


def test_determined_bad_input():
    with pytest.raises(ValueError, match="columns"):
        determined_parameters(default_scene(), [[0.1, 0.2, 0.3]])
    with pytest.raises(ValueError, match="require"):
        determined_parameters(default_scene(), [[0.1, 0.2, 0.3, 0.4]], require="all")


# ---------------------------------------------------------------- the benchmark on random scenes

LOOKUP: dict[str, np.ndarray] = {}


def key(mask) -> str:
    return hashlib.sha1(np.ascontiguousarray(mask, dtype=bool).tobytes()).hexdigest()


class Oracle(FlexEstimator):
    """Knows every test frame's pose by its mask (LOOKUP); an empty mask fails."""

    name = "oracle"

    def estimate(self, frame):
        q = LOOKUP.get(key(frame.mask))
        if q is None or not frame.mask.any():
            return FlexResult.failed("empty-mask")
        return FlexResult(PCCPose.from_array(q), std=np.full(len(q), 0.01))


class Liar(FlexEstimator):
    """Always the same pose, said to be sure: every gross error is overconfident."""

    name = "liar"

    def estimate(self, frame):
        n = self.scene.arm.n_segments
        return FlexResult(PCCPose.from_array([1.5] * n + [0.0, 0.0]), std=np.full(n + 2, 1e-3))


class TemporalOracle(Oracle):
    name = "toracle"
    temporal = True


def fast_sequence(scene, *, T, seed):
    """Stands in for simulate_sequence (its colour images cost most of a second a frame)."""
    poses, masks = scenes_mod.g3_masks(scene, T, seed + 100)
    masks[0] = np.zeros_like(masks[0])  # a lost frame
    return [
        SimpleNamespace(name=f"{i:05d}", pose=PCCPose.from_array(q), mask=m)
        for i, (q, m) in enumerate(zip(poses, masks, strict=True))
    ]


def coarse_determined(scene, truth):
    """The bench's observability test on one-sample-per-pixel masks (ten times cheaper)."""
    return determined_parameters(scene, truth, render=render_mask_coarse)


@pytest.fixture(scope="module")
def lookup():
    table = {}
    for k, s in enumerate((500, 501)):
        sc = random_scene(s)
        for T, extra in ((3, 0), (9, 100)):
            poses, masks = scenes_mod.g3_masks(sc, T, 7 + k + extra)
            table.update({key(m): q for q, m in zip(poses, masks, strict=True)})
    return table


@pytest.fixture
def fake_methods(monkeypatch, lookup):
    monkeypatch.setattr(estimators, "FLEX_METHODS", {"oracle": Oracle, "liar": Liar, "toracle": TemporalOracle})
    monkeypatch.setitem(estimators._TABLES, "flex", estimators.FLEX_METHODS)
    monkeypatch.setattr(scenes_mod, "simulate_sequence", fast_sequence)
    monkeypatch.setattr(scenes_mod, "determined_parameters", coarse_determined)
    LOOKUP.clear()
    LOOKUP.update(lookup)
    yield
    LOOKUP.clear()


def test_g3_masks_are_the_simulators():
    sc = random_scene(500)
    poses, masks = scenes_mod.g3_masks(sc, 2, 7)
    frames = list(simulate_frames(sc, group="G3", n=2, seed=7))
    np.testing.assert_array_equal(poses, [f.pose.as_array() for f in frames])
    for m, f in zip(masks, frames, strict=True):
        assert np.array_equal(m, f.mask)


def test_run_scene_collects_every_method(fake_methods):
    run = scenes_mod.run_scene(500, n=3, seed=7)
    assert set(run.methods) == {"oracle", "liar"} and set(run.sequence) == {"toracle"}
    assert run.truth.shape == (3, run.scene.arm.n_segments + 2)
    np.testing.assert_allclose(run.methods["oracle"].pred, run.truth)
    assert run.determined.shape == run.truth.shape and run.determined.dtype == bool
    s_truth, s_run = run.sequence["toracle"]
    assert len(s_truth) == 9 and len(s_run.status) == 9
    assert scenes_mod._overconfident(run.truth, run.methods["oracle"]) == (0, 0)
    bad, gross = scenes_mod._overconfident(run.truth, run.methods["liar"])
    assert gross >= 1 and bad == gross
    assert scenes_mod.run_scene(500, n=3, seed=7, sequences=False).sequence == {}


def test_scenes_section_tables(fake_methods):
    text = scenes_mod.scenes_section(scenes=2, scene_seed=500, n=3, seed=7, progress=False)
    assert "scene seeds 500-501" in text and "data seeds 7-8" in text
    assert text.count("-- scene 500:") == 1 and text.count("-- scene 501:") == 1
    pooled = [ln for ln in text.splitlines() if ln.startswith("== pooled,")]
    n_seg = sorted({random_scene(s).arm.n_segments for s in (500, 501)})
    assert [f"{n} segments" in p for p, n in zip(pooled, n_seg, strict=True)] == [True] * len(n_seg)
    oracle_acc = [ln for ln in text.splitlines() if ln.startswith("Acc5 oracle")]
    assert oracle_acc and all(set(ln.split()[2:]) <= {"100.0", "-"} for ln in oracle_acc)
    assert "determined" in text and "with pose" in text and "overconf." in text
    assert "9-frame sequence" in text


def test_cli_scenes_option(fake_methods, capsys):
    from poseflex_classic.cli import main

    code = main(
        [
            "bench",
            "--only",
            "flex",
            "--scenes",
            "1",
            "--scene-seed",
            "500",
            "--seed",
            "7",
            "--n",
            "3",
            "--no-progress",
            "--no-sequences",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0 and "1 random scenes (scene seeds 500-500)" in out and "toracle" not in out.split("==")[-1]
    assert main(["bench", "--only", "flex", "--scenes", "0"]) == 2


def fake_section(**kwargs):
    return "FAKE " + " ".join(f"{k}={v}" for k, v in sorted(kwargs.items()))


def test_bench_without_scenes_unchanged(monkeypatch, capsys):
    from poseflex_classic.cli import _bench, main

    monkeypatch.setitem(_bench.BENCH_SECTIONS, "flex", f"{__name__}:fake_section")
    assert main(["bench", "--only", "flex", "--n", "4", "--seed", "3", "--no-progress"]) == 0
    assert capsys.readouterr().out.strip() == "FAKE n=4 progress=False quick=False seed=3"
