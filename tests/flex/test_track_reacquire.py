"""Tests of the tracker's re-acquisition on the mask misfit and of frames whose processing raises."""

from __future__ import annotations

import numpy as np
import pytest

from poseflex_classic.estimators import FlexFrame
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.model.arm import canonical_array
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.sim.sequence import sample_trajectory
from poseflex_classic.flex.track.estimator import TrackingEstimator


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def tracker(scene):
    return TrackingEstimator(scene)


@pytest.fixture(scope="module")
def truth():
    return sample_trajectory(18, rng=21)


def _frames(scene, poses):
    return [FlexFrame(f"{i:05d}", mask=render_mask(scene, canonical_array(q))) for i, q in enumerate(poses)]


def test_a_track_locked_on_a_wrong_pose_reacquires_within_three_frames(scene, tracker, truth):
    # the first 6 masks show a pose 25 deg off in the first bend: the track locks onto it; from
    # frame 6 on the masks are right, and the fits on them disagree with the track
    shown = truth.copy()
    shown[:6, 0] += np.radians(25.0)
    res = list(tracker.estimate_sequence(_frames(scene, shown)))
    q = np.array([r.pose.as_array() for r in res])
    err = flex_errors_deg(truth, q).max(axis=1)
    assert np.all(err[:6] > 15.0)  # locked on what the masks showed
    assert np.all(err[9:] < 5.0)  # back on the arm within 3 frames of the first right mask
    assert any(r.extras["track"] in ("reinit", "init") for r in res[6:9])
    assert all(r.ok for r in res)


def test_smoothing_restarts_at_the_reacquisition(scene, tracker, truth):
    shown = truth.copy()
    shown[:6, 0] += np.radians(25.0)
    smooth = TrackingEstimator(scene, smooth=True, fit=tracker.fit)
    res = list(smooth.estimate_sequence(_frames(scene, shown)))
    q = np.array([r.pose.as_array() for r in res])
    err = flex_errors_deg(truth, q).max(axis=1)
    assert np.all(err[9:] < 5.0)
    err_shown = flex_errors_deg(shown[:5], q[:5]).max(axis=1)
    assert np.all(err_shown < 5.0)  # the jump is not spread back over the frames before it


class _Raising:
    """Wraps the solver: ``solve`` raises (a KeyError, which nothing expects) on chosen frames."""

    def __init__(self, solver, frames):
        self._solver, self._frames, self.frame = solver, set(frames), -1

    def local_distance_image(self, obs):
        self.frame += 1
        return self._solver.local_distance_image(obs)

    def solve(self, *args, **kwargs):
        if self.frame in self._frames:
            raise KeyError("boom")
        return self._solver.solve(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._solver, name)


def test_a_frame_that_raises_is_a_row_and_the_sequence_goes_on(scene, tracker, truth, monkeypatch):
    monkeypatch.setattr(tracker, "solver", _Raising(tracker.solver, {5, 6}))
    res = list(tracker.estimate_sequence(_frames(scene, truth)))
    assert len(res) == len(truth)
    assert [r.status for r in res[5:7]] == ["predicted"] * 2
    assert all(r.extras["measurement"].startswith("solver: KeyError") for r in res[5:7])
    assert all(r.status == "ok" for r in res[8:])
    err = flex_errors_deg(truth, np.array([r.pose.as_array() for r in res])).max(axis=1)
    assert err[5:7].max() < 5.0  # the motion model carried the pose over the two frames
    assert err[8:].max() < 5.0


def test_a_first_frame_that_raises_is_a_failed_row_with_its_reason(scene, tracker, truth, monkeypatch):
    monkeypatch.setattr(tracker, "solver", _Raising(tracker.solver, {0}))
    monkeypatch.setattr(tracker, "_fit_pick", lambda frame: (_ for _ in ()).throw(KeyError("boom")))
    res = list(tracker.estimate_sequence(_frames(scene, truth[:3])))
    assert len(res) == 3
    assert not res[0].ok and res[0].status.startswith("solver: KeyError")
    assert res[0].pose is None
    assert tracker.bank.k == 3  # every frame was stepped


def test_another_estimator_as_the_fit_measures_every_frame_and_is_scored_by_its_misfit(scene, truth):
    """A fit without ``init`` (the skeleton) is called cold on each frame: measured rows, not
    ``predicted`` ones (a ``TypeError`` on ``init=`` made every warm frame a predicted row)."""
    from poseflex_classic.flex.skeleton.estimator import SkeletonEstimator

    trk = TrackingEstimator(scene, fit=SkeletonEstimator(scene))
    res = list(trk.estimate_sequence(_frames(scene, truth[:10])))
    assert all(r.ok for r in res)
    assert sum(r.status == "ok" for r in res) >= 8
    assert all(np.isfinite(r.extras["misfit_px"]) for r in res if r.status == "ok")
    assert all(not str(r.extras["measurement"]).startswith("solver:") for r in res)
    err = flex_errors_deg(truth[:10], np.array([r.pose.as_array() for r in res]))
    assert np.median(np.max(err, axis=1)) < 10.0
    with pytest.raises(TypeError):
        TrackingEstimator(scene, fit=object())


def test_the_fit_s_cold_pick_takes_a_track_out_of_a_wrong_basin_that_fits_the_mask():
    # random scene 1006 (a tuning seed): with the second bend straight the arm renders within
    # 0.54 px of the mask of a -12.5 deg bend (good_misfit there is 1.4 px), so a track started
    # there is never gated nor re-acquired; the fit's cold pick (0.13 px) takes it over
    from poseflex_classic.flex.sim.random_scene import random_scene

    scene = random_scene(1006, name="random-scene-1006")
    right = np.radians([33.7, -12.5, -8.7, 91.9])
    wrong = np.radians([32.8, 0.0, -8.5, 91.9])
    frames = [FlexFrame(f"{i}", mask=render_mask(scene, wrong if i < 3 else right)) for i in range(13)]
    err = {}
    for every in (0, 10):
        trk = TrackingEstimator(scene, pick_every=every)
        res = list(trk.estimate_sequence(frames))
        assert all(r.status == "ok" for r in res)
        assert max(r.extras["misfit_px"] for r in res[3:]) < trk.good_misfit_px  # the wrong basin fits
        err[every] = flex_errors_deg(np.repeat(right[None], 13, 0), np.array([r.pose.as_array() for r in res]))
    assert np.all(err[0][3:, 1] > 10.0)  # without the pick: locked on the straight bend for good
    assert np.all(err[10][10:].max(axis=1) < 3.0)  # the pick at frame 10 re-initialised it


def test_pick_floor_skips_a_pick_that_cannot_take_over_and_keeps_the_one_that_can(monkeypatch):
    from poseflex_classic.flex.sim.random_scene import random_scene

    scene = random_scene(1006, name="random-scene-1006")
    right = np.radians([33.7, -12.5, -8.7, 91.9])
    wrong = np.radians([32.8, 0.0, -8.5, 91.9])
    calls = {}
    for start in ("wrong", "right"):
        shown = [wrong if (start == "wrong" and i < 3) else right for i in range(13)]
        frames = [FlexFrame(f"{i}", mask=render_mask(scene, q)) for i, q in enumerate(shown)]
        for floor in (False, True):
            trk = TrackingEstimator(scene, pick_floor=floor)
            n = [0]
            pick = trk._fit_pick
            monkeypatch.setattr(
                trk, "_fit_pick", lambda frame, n=n, pick=pick: (n.__setitem__(0, n[0] + 1), pick(frame))[1]
            )
            res = list(trk.estimate_sequence(frames))
            calls[start, floor] = n[0]
            err = flex_errors_deg(np.repeat(right[None], 13, 0), np.array([r.pose.as_array() for r in res]))
            assert np.all(err[10:].max(axis=1) < 3.0), (start, floor)
    # the first frame's cold search always asks; at frame 10 the right track misfits at the
    # sequence's least (0.13 px): a pick would need half that, so it is skipped
    assert calls["right", False] == 2 and calls["right", True] == 1, calls
    assert calls["wrong", True] == 2, calls  # the wrong basin (0.54 px) still gets its pick
