"""Tests of the tracker (method ``track``): synthetic measurements, rendered sequences, video."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from poseflex_classic.estimators import FlexFrame, FlexResult, available, get_flex
from poseflex_classic.flex.eval.metrics import flex_errors_deg
from poseflex_classic.flex.mask import signed_distance_crop
from poseflex_classic.flex.model.arm import PCCPose, canonical_array
from poseflex_classic.flex.model.scene import default_scene
from poseflex_classic.flex.sim.render import render_mask
from poseflex_classic.flex.sim.sequence import plan_sequence, sample_trajectory, simulate_sequence
from poseflex_classic.flex.track.branches import BranchTracker, Measurement
from poseflex_classic.flex.track.estimator import TrackingEstimator
from poseflex_classic.flex.track.kalman import (
    PoseTracker,
    align_measurement,
    filter_measurements,
    smooth_states,
)

SIGMA = np.radians([1.5, 2.0, 0.7, 1.5])


def _noisy(truth, rng, sigma=SIGMA):
    z = truth + rng.normal(0.0, 1.0, truth.shape) * sigma
    return canonical_array(z)  # what a per-frame estimator reports


def _state_q(steps):
    return np.array([s.x[:4] if s.x is not None else np.full(4, np.nan) for s in steps])


def test_registered():
    assert "track" in available("flex")
    assert get_flex("track") is TrackingEstimator


def test_align_measurement_picks_the_equivalent_form_and_unwraps_roll():
    pred = np.array([-0.4, 0.3, 0.1, 2 * np.pi + 0.2])
    z_canon = canonical_array(pred)  # (0.4, -0.3, 0.1, 0.2 - pi)
    za, d2 = align_measurement(z_canon, pred)
    np.testing.assert_allclose(za, pred, atol=1e-12)
    assert d2 < 1e-20


def test_gap_is_filled_with_predicted_growing_sigma():
    rng = np.random.default_rng(0)
    truth = sample_trajectory(90, rng=1)
    z = _noisy(truth, rng)
    z[40:55] = np.nan  # half a second lost
    steps = filter_measurements(z, np.broadcast_to(SIGMA, z.shape))
    assert all(s.x is not None for s in steps)
    assert [s.used for s in steps[40:55]] == [False] * 15
    sig = np.array([np.sqrt(np.diag(s.P)[:4]) for s in steps])
    assert np.all(np.diff(sig[40:55], axis=0) > 0)  # the sigma grows through the gap
    err = flex_errors_deg(truth, _state_q(steps))
    assert np.all(np.isfinite(err))
    assert np.median(err[40:55], axis=0).max() < 15.0  # extrapolated, not lost


def test_canonical_flip_in_measurements_does_not_make_the_track_jump():
    # the first bend crosses zero, so the canonical measurements flip roll by pi
    T = 60
    t = np.arange(T) / 30
    truth = np.column_stack([0.4 * np.cos(2.0 * t), 0.5 + 0.0 * t, 0.05 * t, 1.0 + 0.5 * t])
    rng = np.random.default_rng(1)
    z = _noisy(truth, rng, SIGMA / 3)
    assert np.abs(np.diff(z[:, -1])).max() > 2.5  # the measurements do jump
    steps = filter_measurements(z, np.broadcast_to(SIGMA / 3, z.shape))
    x = _state_q(steps)
    assert all(s.used for s in steps)
    assert np.abs(np.diff(x[:, -1])).max() < 0.2  # the state's roll is continuous
    err = flex_errors_deg(truth, x)
    assert np.nanmax(err) < 6.0


def test_gating_rejects_an_outlier():
    rng = np.random.default_rng(2)
    truth = sample_trajectory(60, rng=3)
    z = _noisy(truth, rng)
    z[30] = canonical_array(truth[30] + np.array([0.6, -0.5, 0.2, 1.2]))
    steps = filter_measurements(z, np.broadcast_to(SIGMA, z.shape))
    assert steps[30].reason == "gated" and not steps[30].used
    assert sum(not s.used for s in steps) == 1  # the other frames were all accepted
    err = flex_errors_deg(truth[30:31], _state_q(steps)[30:31])
    assert err.max() < 5.0


def test_persistent_disagreement_reinitialises():
    tr = PoseTracker(2, max_rejects=2)
    R = np.diag(SIGMA**2)
    tr.step(np.array([0.5, 0.2, 0.0, 0.0]), R)
    reasons = [tr.step(np.array([1.0, -0.5, 0.3, 1.5]), R).reason for _ in range(4)]
    assert reasons[:2] == ["gated", "gated"] and reasons[2] == "reinit"
    assert reasons[3] == "ok"


def test_smoothing_does_not_carry_a_reinitialisation_back_into_the_track_before_it():
    # 20 frames at one pose, then a persistent other one: the filter gates, then re-initialises;
    # the smoother must not treat that jump as motion and bend the first stretch toward it
    rng = np.random.default_rng(7)
    a, b = np.array([0.5, 0.2, 0.0, 0.0]), np.array([1.0, -0.5, 0.3, 1.5])
    z = np.vstack([a + rng.normal(0, 1, (20, 4)) * SIGMA / 4, b + rng.normal(0, 1, (20, 4)) * SIGMA / 4])
    steps = filter_measurements(z, np.broadcast_to(SIGMA / 4, z.shape), max_rejects=2)
    k = next(i for i, s in enumerate(steps) if s.reason == "reinit")
    tr = PoseTracker(2)
    xs, _ = smooth_states(steps, tr.F, tr.Q)
    before = flex_errors_deg(np.broadcast_to(a, (k - 2, 4)), xs[: k - 2, :4])
    after = flex_errors_deg(np.broadcast_to(b, (40 - k, 4)), xs[k:, :4])
    assert before.max() < 2.0, before.max(axis=0)
    assert after.max() < 2.0, after.max(axis=0)


def test_rts_smoothing_reduces_error():
    rng = np.random.default_rng(4)
    truth = sample_trajectory(150, rng=5)
    z = _noisy(truth, rng)
    z[rng.random(150) < 0.1] = np.nan
    tr = PoseTracker(2)
    steps = filter_measurements(z, np.broadcast_to(SIGMA, z.shape))
    xs, _ = smooth_states(steps, tr.F, tr.Q)
    e_meas = np.nanmedian(flex_errors_deg(truth, z), axis=0)
    e_filt = np.median(flex_errors_deg(truth, _state_q(steps)), axis=0)
    e_smooth = np.median(flex_errors_deg(truth, xs[:, :4]), axis=0)
    assert np.all(e_filt < e_meas)
    assert np.all(e_smooth < 0.85 * e_filt)


def test_smoother_fills_frames_before_the_first_measurement():
    rng = np.random.default_rng(6)
    truth = sample_trajectory(40, rng=7)
    z = _noisy(truth, rng)
    z[:3] = np.nan
    tr = PoseTracker(2)
    steps = filter_measurements(z, np.broadcast_to(SIGMA, z.shape))
    assert steps[0].x is None
    xs, Ps = smooth_states(steps, tr.F, tr.Q)
    assert np.all(np.isfinite(xs)) and np.all(np.isfinite(Ps))
    assert flex_errors_deg(truth[:3], xs[:3, :4]).max() < 10.0


# ---------------------------------------------------------------------- branches


def _two_branches(T=60, seed=8):
    """A true trajectory and a wrong branch (bend 2 and roll off by a constant) that fits worse."""
    truth = sample_trajectory(T, rng=seed)
    return truth, truth + np.array([0.15, 0.6, 0.0, 0.3])


def _warm_measure(q_pred, k, truth, wrong, rng):
    """A warm fit: it slides into the branch nearest the prediction; the true one is cheaper."""
    d_t = align_measurement(canonical_array(truth[k]), q_pred)[1]
    d_w = align_measurement(canonical_array(wrong[k]), q_pred)[1]
    on_truth = d_t <= d_w
    z = _noisy((truth if on_truth else wrong)[k], rng)
    cost = (10.0 if on_truth else 25.0) + rng.normal(0.0, 3.0)
    return Measurement(z, np.diag(SIGMA**2), cost)


def _run_bank(bank, truth, wrong, rng, candidates, spawn_at=None):
    out = []
    for k in range(len(truth)):
        if k == 0:
            step = bank.start(candidates)
        else:
            step = bank.step([_warm_measure(h.tracker.predict()[0][:4], k, truth, wrong, rng) for h in bank.hyps])
            if k == spawn_at:
                assert bank.spawn(Measurement(_noisy(truth[k], rng), np.diag(SIGMA**2), 10.0))
                step = bank.best.steps[-1]
        out.append(step.x[:4])
    return flex_errors_deg(truth, np.array(out))


def test_wrong_branch_start_is_corrected_within_the_window():
    truth, wrong = _two_branches()
    R = np.diag(SIGMA**2)
    rng = np.random.default_rng(9)
    # frame 0: the cold fit ranks the wrong branch first (a little cheaper on this one frame)
    cands = [Measurement(_noisy(wrong[0], rng), R, 9.0), Measurement(_noisy(truth[0], rng), R, 10.0)]
    single = _run_bank(BranchTracker(2, max_hypotheses=1), truth, wrong, np.random.default_rng(10), cands)
    assert np.median(single[10:, 1]) > 20.0  # one track locks onto the wrong branch and stays
    bank = BranchTracker(2, max_hypotheses=3, window=8)
    err = _run_bank(bank, truth, wrong, np.random.default_rng(10), cands)
    assert len(bank.hyps) == 1
    assert np.all(err[8:] < 8.0)  # pruned to the true branch after the 8-frame window
    assert len(bank.best.steps) == len(truth)


def test_spawned_branch_takes_over_when_it_fits_better():
    truth, wrong = _two_branches(T=50, seed=12)
    rng = np.random.default_rng(13)
    bank = BranchTracker(2, window=6)
    err = _run_bank(bank, truth, wrong, rng, [Measurement(_noisy(wrong[0], rng), np.diag(SIGMA**2), 9.0)], 20)
    assert np.median(err[5:20, 1]) > 20.0  # wrong until the cold check finds the other branch
    assert np.all(err[27:] < 8.0)  # and right within the window after it


def _banded_run(incumbent_misfit, newcomer_misfit, T=30, spawn_at=5):
    """A bank scored on misfits within the band (0.5, 1.0): the track on the truth, a wrong-branch
    newcomer spawned at ``spawn_at``; each frame's misfits are the given ones plus a little noise."""
    truth, wrong = _two_branches(T=T, seed=21)
    rng = np.random.default_rng(22)
    R = np.diag(SIGMA**2)
    bank = BranchTracker(2, window=8, margin=1.5, score_band=(0.5, 1.0))
    bank.start([Measurement(_noisy(truth[0], rng), R, misfit=incumbent_misfit)])
    for k in range(1, T):
        ms = []
        for h in bank.hyps:
            on_truth = h is bank.hyps[0] and h.born == 0
            z = _noisy((truth if on_truth else wrong)[k], rng)
            mf = (incumbent_misfit if on_truth else newcomer_misfit) + abs(rng.normal(0.0, 0.02))
            ms.append(Measurement(z, R, cost=1e3, misfit=mf))  # the cost is not the score
        bank.step(ms)
        if k == spawn_at:
            assert bank.spawn(Measurement(_noisy(wrong[k], rng), R, misfit=newcomer_misfit))
    return truth, wrong, bank


def test_a_newcomer_that_fits_the_masks_no_better_does_not_take_over():
    # both explain the masks (misfits below the band's floor): the running track stays
    truth, _, bank = _banded_run(0.3, 0.1)
    assert len(bank.hyps) == 1 and bank.best.born == 0
    assert flex_errors_deg(truth[-1:], bank.best.tracker.x[None, :4])[0].max() < 8.0
    # neither does (both above the cap, an occluded stretch): the running track stays
    truth, _, bank = _banded_run(2.0, 1.2)
    assert len(bank.hyps) == 1 and bank.best.born == 0


def test_a_newcomer_that_explains_the_masks_where_the_track_does_not_takes_over():
    _, wrong, bank = _banded_run(0.9, 0.2)
    assert len(bank.hyps) == 1 and bank.best.born == 5
    assert flex_errors_deg(wrong[-1:], bank.best.tracker.x[None, :4])[0].max() < 8.0


def test_an_unusable_measurement_scores_its_misfit_never_its_cost():
    assert np.isnan(Measurement(None, None, cost=358.0).score)
    assert Measurement(None, None, cost=358.0, misfit=4.0).score == 4.0
    assert Measurement(np.zeros(4), np.eye(4), cost=7.0).score == 7.0  # no misfit: the cost (one estimator's)


def test_cropped_signed_distance_matches_the_full_one_near_the_mask():
    from poseflex_classic.flex.mask import mask_signed_distance

    m = np.zeros((120, 160), bool)
    cv2.circle(m.view(np.uint8), (150, 60), 25, 1, -1)  # touches the right image border
    m[20:30, 40:70] = True
    full = mask_signed_distance(m, pad=16)
    crop = signed_distance_crop(m, pad=16, margin=10)
    assert crop.shape == full.shape
    rows, cols = np.nonzero(full < 10.5)  # within the margin of the mask: exact
    np.testing.assert_allclose(crop[rows, cols], full[rows, cols], atol=1e-4)
    assert np.all(crop <= full + 1e-4)  # elsewhere a lower bound


# ---------------------------------------------------------------------- rendered


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def short_sequence(scene):
    plan = plan_sequence(14, seed=11, lost=0.0, partial=0.0, blur=0.0)
    events = plan.events.copy()
    events[6:9] = "lost"
    plan = type(plan)(plan.poses, events, plan.fps)
    return plan, list(simulate_sequence(scene, plan, seed=11))


@pytest.fixture(scope="module")
def tracker(scene):
    return TrackingEstimator(scene)


def test_rendered_gap_is_filled(short_sequence, tracker):
    plan, frames = short_sequence
    res = list(tracker.estimate_sequence([FlexFrame(f.name, mask=f.mask) for f in frames]))
    assert [r.status for r in res[6:9]] == ["predicted"] * 3
    assert all(r.extras["measurement"] == "empty-mask" for r in res[6:9])
    assert all(r.ok and np.all(np.isfinite(r.std)) for r in res)
    q = np.array([r.pose.as_array() for r in res])
    err = flex_errors_deg(plan.poses, q)
    assert np.median(err[:6], axis=0).max() < 3.0
    assert err[6:9].max() < 10.0
    sig = np.array([r.std for r in res])
    assert np.all(sig[8] > sig[5])


def test_lost_first_frames_get_the_prior_then_the_track(short_sequence, tracker):
    plan, frames = short_sequence
    empty = np.zeros_like(frames[0].mask)
    seq = [FlexFrame("lost0", mask=empty), FlexFrame("lost1", mask=empty)]
    seq += [FlexFrame(f.name, mask=f.mask) for f in frames[:4]]
    res = list(tracker.estimate_sequence(seq))
    assert [r.status for r in res[:2]] == ["predicted"] * 2
    assert all(r.extras["track"] == "prior" for r in res[:2])
    assert all(np.all(np.isfinite(r.pose.as_array())) and np.all(np.isfinite(r.std)) for r in res)
    # the prior's sigma is the joint range, far wider than a measured frame's
    assert np.all(res[0].std > 5 * res[3].std)
    err = flex_errors_deg(plan.poses[:4], np.array([r.pose.as_array() for r in res[2:]]))
    assert err.max() < 5.0


def test_a_bend_the_masks_do_not_show_keeps_its_uncertainty(scene, tracker):
    # the frame of the fit's hidden-bend test, eight times: every beta from about -64 deg to the
    # limit renders the same mask, so no number of such frames tells beta; the track must not
    # grow confident in it (counting the fit's unresolved beta as a loose measurement frame after
    # frame took its sigma from 30 to 13 deg here), while the seen parameters stay measured
    q = np.radians([48.9, -35.0, -17.0, 101.3])
    mask = render_mask(scene, q)
    res = list(tracker.estimate_sequence([FlexFrame(f"{i}", mask=mask) for i in range(8)]))
    assert all(r.ok for r in res)
    std = np.degrees(np.array([r.std for r in res]))
    assert np.all(std[:, 1] > 45.0), std[:, 1]
    assert np.all(std[-1, [0, 2, 3]] < 3.0), std[-1]
    err = flex_errors_deg(q[None], res[-1].pose.as_array()[None])[0]
    assert np.all(err[[0, 2, 3]] < 2.0), err


def test_a_parameter_without_a_sigma_is_measured_loosely_and_an_unresolved_one_not_at_all(tracker):
    pose = PCCPose.from_array([0.5, 0.2, 0.0, 1.0])
    unreported = tracker.as_measurement(FlexResult(pose, "ok", 1.0, None, {"rms_px": 0.5}))
    np.testing.assert_allclose(np.sqrt(np.diag(unreported.R)), tracker.unresolved_sigma)
    unresolved = tracker.as_measurement(FlexResult(pose, "ok", 1.0, np.radians([1, np.inf, 1, 1]), {"rms_px": 0.5}))
    sd = np.sqrt(np.diag(unresolved.R))
    assert sd[1] > 10.0 and np.all(sd[[0, 2, 3]] < np.radians(2.0)), sd


def test_video_with_a_corrupt_frame(tmp_path, scene, short_sequence, tracker):
    from poseflex_classic.flex.io.video import VideoSource

    _, frames = short_sequence
    path = tmp_path / "clip.avi"
    H, W = scene.camera.shape
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert vw.isOpened()
    for f in frames[:6]:
        vw.write(np.ascontiguousarray(f.image[..., ::-1]))
    vw.release()
    data = bytearray(path.read_bytes())
    soi = [i for i in range(len(data) - 3) if data[i : i + 3] == b"\xff\xd8\xff"]
    assert len(soi) >= 6
    a, b = soi[3], soi[4]  # wreck the 4th frame's JPEG data (keep the AVI chunk sizes)
    data[a + 2 : a + (b - a) // 2] = bytes((b - a) // 2 - 2)
    path.write_bytes(bytes(data))
    src = VideoSource(path, scene)
    res = list(tracker.estimate_sequence(src))
    assert len(res) == 6
    assert [r.status for r in res[:3]] == ["ok"] * 3 and [r.status for r in res[4:]] == ["ok"] * 2
    assert res[3].status in ("predicted",) or not res[3].ok


@pytest.mark.slow
def test_cli_sequence_same_bytes_and_track_smooth(tmp_path, capsys):
    from poseflex_classic.cli import main
    from poseflex_classic.flex.io.dataset import read_pose_csv

    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        argv = ["simulate", "flex", "--sequence", "5", "--seed", "4", "--out", str(out), "--no-progress"]
        assert main([*argv, "--lost", "0.2", "--partial", "0.2"]) == 0
    for rel in ("poses.csv", "events.csv", "masks/00002.png", "images/00004.png"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    events = (a / "events.csv").read_text().split()
    assert sum(e.endswith(",lost") for e in events) == 1
    out = tmp_path / "track.csv"
    assert main(["estimate", "flex", str(a), "--method", "track", "--smooth", "--out", str(out), "--no-progress"]) == 0
    table = read_pose_csv(out)
    assert len(table.frames) == 5 and np.all(np.isfinite(table.q)) and np.all(np.isfinite(table.std))
    assert set(table.status) <= {"ok", "predicted"} and "predicted" in table.status
    assert main(["estimate", "flex", str(a), "--method", "fit", "--smooth", "--no-progress"]) == 2
    assert "cannot smooth" in capsys.readouterr().err
    # a video of the same frames, through the CLI
    scene_yaml = a / "scene.yaml"
    video = tmp_path / "clip.avi"
    first = cv2.imread(str(a / "images" / "00000.png"))
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, first.shape[1::-1])
    for k in range(5):
        vw.write(cv2.imread(str(a / "images" / f"{k:05d}.png")))
    vw.release()
    out_v = tmp_path / "video.csv"
    argv = ["estimate", "flex", str(video), "--scene", str(scene_yaml), "--method", "track", "--out", str(out_v)]
    assert main([*argv, "--no-progress"]) == 0
    assert len(read_pose_csv(out_v).frames) == 5
    assert main(["estimate", "flex", str(video), "--method", "track", "--no-progress"]) == 2


def test_colour_frames_are_segmented_with_the_track_s_prediction_as_prior(scene, short_sequence, monkeypatch):
    """Colour frames without masks: segmented by the tracker's own segmenter, with
    ``segment_prior`` the best track's predicted render its prior once a track explains the
    masks (issue 18); none before, none without the option."""
    from poseflex_classic.flex.segment import iou

    plan, frames = short_sequence
    trk = TrackingEstimator(scene, segment_prior=True)
    priors = []
    call = trk.segmenter.__class__.__call__
    monkeypatch.setattr(
        trk.segmenter.__class__, "__call__", lambda s, im, prior=None: priors.append(prior) or call(s, im, prior)
    )
    res = list(trk.estimate_sequence([FlexFrame(f.name, image=f.image) for f in frames[:6]]))
    assert len(priors) == 6 and priors[0] is None
    assert all(p is not None and iou(p, f.clean_mask) > 0.7 for p, f in zip(priors[2:], frames[2:6], strict=True))
    err = flex_errors_deg(plan.poses[:6], np.array([r.pose.as_array() for r in res]))
    assert [r.status for r in res] == ["ok"] * 6 and np.median(np.max(err, axis=1)) < 5.0
    priors.clear()
    trk.segment_prior = False
    list(trk.estimate_sequence([FlexFrame(f.name, image=f.image) for f in frames[:3]]))
    assert priors == [None] * 3


def test_velocity_damping_stops_the_drift_of_a_parameter_the_measurement_no_longer_sees():
    # a bend moving at 1 rad/s, measured for 20 frames, then only echoed (sigma 100 rad) for 20
    T = 40
    t = np.arange(T) / 30.0
    truth = np.zeros((T, 4))
    truth[:, 0] = 0.3 + 0.5 * t
    truth[:, 1] = 0.2 + 1.0 * t
    z = truth.copy()
    z[20:, 1] = truth[19, 1]  # an echo: the fit's solve stays where it started
    sig = np.broadcast_to(np.radians([0.5, 0.5, 0.5, 0.5]), z.shape).copy()
    sig[20:, 1] = 100.0
    drift = {}
    for damp in (0.0, 1.0):
        q = _state_q(filter_measurements(z, sig, vel_damp=damp))
        drift[damp] = q[-1, 1] - q[19, 1]
        assert np.allclose(q[20:, 0], truth[20:, 0], atol=np.radians(1.0))  # the measured bend is tracked
    assert drift[0.0] > np.radians(30)  # plain constant velocity: carried on at ~1 rad/s
    assert abs(drift[1.0]) < 0.2 * drift[0.0]
    with pytest.raises(ValueError):
        PoseTracker(2, vel_damp=1.5)


class _Stub:
    """A fit that reports given poses and one-sigmas, frame by frame (no init: called cold)."""

    def __init__(self, poses, stds):
        self.poses, self.stds, self.i = poses, stds, -1

    def estimate(self, frame):
        self.i = int(frame.name)
        return FlexResult(PCCPose.from_array(self.poses[self.i]), "ok", 1.0, self.stds[self.i], {"rms_px": 0.1})


def test_the_reported_sigma_spans_the_frame_s_own_fit_and_the_track_s_departure_from_it(scene):
    # 10 frames measured tightly, then 6 whose fit says 4 deg more in the first bend with a 6 deg
    # sigma: the filter moves only part of the way and, fusing them, would report about 1 deg
    truth = sample_trajectory(16, rng=5)
    z = truth.copy()
    z[10:, 0] += np.radians(4.0)
    std = np.full(truth.shape, np.radians(0.3))
    std[10:, 0] = np.radians(6.0)
    frames = [FlexFrame(f"{i}", mask=render_mask(scene, canonical_array(q))) for i, q in enumerate(truth)]
    out = {}
    for w in (0.0, 1.0):
        trk = TrackingEstimator(scene, fit=_Stub(z, std), fit_sigma_weight=w, fit_gap_weight=8.0 * w)
        out[w] = list(trk.estimate_sequence(frames))
        assert [r.status for r in out[w]] == ["ok"] * 16
    plain = np.degrees([r.std[0] for r in out[0.0][10:]])
    honest = np.degrees([r.std[0] for r in out[1.0][10:]])
    gap = np.degrees(np.abs([r.extras["fit_pose"].as_array()[0] - r.pose.as_array()[0] for r in out[1.0][10:]]))
    assert np.all(plain < 2.0), plain  # the filter alone: overconfident about what the fit barely sees
    assert np.all(honest >= 6.0 - 1e-9), honest  # never surer than the frame's own fit
    assert np.all(honest >= 8.0 * gap - 1e-9) and gap.max() > 0.5, (honest, gap)
    tight = np.degrees(out[1.0][5].std[[1, 2, 3]])  # a tightly measured frame stays tight
    assert np.all((tight >= 0.3 - 1e-9) & (tight < 2.0)), tight
